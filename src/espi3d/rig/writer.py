"""Write a complete simulated experiment (docs/experiment-format.md) plus its ground truth."""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..camera import save_cameras
from ..errors import Espi3dError
from ..io import atomic_path, atomic_write_text, write_ply
from .config import RigConfig
from .espi import EspiCamera
from .loading import amplitude_nm, displacement, load_factor, schedule, unit_field
from .render import (ARUCO_DICTIONARY, make_cameras, marker_ids, markers_out_of_view, pixel_rays, position_camera,
                     render_view, table_angles_deg)
from .specimens import MATERIAL_PAINT, build_specimen, sample_surface, scene_mesh, specimen_mesh

__all__ = ["simulate", "experiment_spec"]

log = logging.getLogger(__name__)


def experiment_spec(cfg: RigConfig, specimen, cameras) -> dict:
    """The ``experiment.toml`` structure (and pressure table) of a simulated experiment."""
    t, p = schedule(cfg)
    return {
        "name": f"{cfg.specimen}-sim-seed{cfg.seed}" if cfg.family is None
        else f"{cfg.family}-{cfg.specimen}-sim-seed{cfg.seed}",
        "specimen": cfg.specimen,
        "espi": {
            "wavelength_nm": float(cfg.wavelength_nm),
            "phase_steps": int(cfg.phase_steps),
            "phase_step_rad": float(cfg.phase_step_rad),
            "phase_sign": int(cfg.phase_sign),
            "frame_rate_hz": float(cfg.frame_rate_hz),
        },
        "illumination": {"direction": [float(x) for x in cfg.illumination_direction]},
        "cameras": [
            {"name": c.name, "pixel_size_um": float(cfg.pixel_size_um), "width_px": int(c.width), "height_px": int(c.height)}
            for c in cameras
        ],
        "gcp": _gcp_spec(cfg, specimen),
        "multiview": {"table_angles_deg": [float(a) for a in table_angles_deg(cfg)], "table_axis": [0.0, 0.0, 1.0]},
        "pressure": {"time_s": t.tolist(), "iop_mmhg": p.tolist()},
    }


def _gcp_spec(cfg: RigConfig, specimen) -> dict:
    """``[gcp]`` of the experiment: the markers' positions under their names, and their design."""
    names = marker_ids(cfg, specimen)
    if cfg.marker_design == "aruco":
        design = {"design": "aruco", "aruco_dictionary": ARUCO_DICTIONARY}
    else:
        design = {"design": "disk_cross", "cross": "brighter" if cfg.marker_design == "dark_disk_bright_cross" else "darker",
                  "disk_diameter_mm": 2.0 * specimen.marker_radius_mm, "cross_width_mm": 2.0 * specimen.cross_half_width_mm}
    gcp = {"markers_mm": {names[k]: [float(x) for x in v] for k, v in specimen.markers_mm.items()}, "marker": design}
    if cfg.marker_layout == "square" and cfg.marker_design != "aruco":
        # four identical markers on a square: the experiment names the one nearest the first camera
        cam1 = make_cameras(cfg, specimen)[0].center_mm
        nearest = min(specimen.markers_mm, key=lambda k: np.linalg.norm(specimen.markers_mm[k] - cam1))
        gcp = {"nearest_first_camera": names[nearest], **gcp}
    return gcp


def _check_out_dir(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise Espi3dError("exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()) and not force:
        raise Espi3dError("folder is not empty (use --force to overwrite)", out)


def simulate(out_dir: str | Path, config: RigConfig = RigConfig(), *, force: bool = False,
             progress: Callable[[float, str], None] | None = None) -> Path:
    """Simulate an inflation test on the virtual ESPI-3D rig and write the experiment folder.

    Parameters
    ----------
    out_dir : str or Path
        Experiment folder to create; it must be absent or empty unless ``force``.
    config : RigConfig
        The rig (``RigConfig.preset(specimen, small=...)``).
    force : bool
        Write into a non-empty folder (existing files of the same names are replaced).
    progress : callable, optional
        ``progress(fraction, message)``.

    Returns
    -------
    Path
        The experiment folder.
    """
    from ..experiment import write_experiment

    cfg = config
    out = Path(out_dir)
    _check_out_dir(out, force)
    out.mkdir(parents=True, exist_ok=True)
    # Overwriting: drop the previous simulation's data so that no stale image or state survives
    # (results/ and anything else in the folder is left alone).
    for sub in ("multiview", "espi", "truth"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    t0 = time.perf_counter()
    spec = build_specimen(cfg)
    cams = make_cameras(cfg, spec)
    angles = table_angles_deg(cfg)
    time_s, iop = schedule(cfg)
    total = len(cams) * (len(angles) + len(time_s)) + 2
    done = 0

    def tick(msg):
        nonlocal done
        done += 1
        if progress:
            progress(done / total, msg)

    _check_markers_in_view(cams, spec, cfg)
    write_experiment(out, experiment_spec(cfg, spec, cams))
    _write_multiview(out, cfg, spec, cams, angles, tick)
    _write_espi(out, cfg, spec, cams, iop, tick)
    _write_truth(out, cfg, spec, cams, angles, time_s, iop, tick)
    log.info("simulated %s experiment in %s (%.1f s)", cfg.specimen, out, time.perf_counter() - t0)
    return out


def _check_markers_in_view(cams, spec, cfg: RigConfig) -> None:
    """Every marker must be in every camera's view at the measuring position (GCP detection)."""
    name = markers_out_of_view(cams, spec, cfg)
    if name is not None:
        raise Espi3dError(f"{name}: a marker falls outside the image at the measuring position; increase distance_mm")


def _write_multiview(out: Path, cfg: RigConfig, spec, cams, angles, tick) -> None:
    """The rotary-table sequence: ``multiview/<camera>/<position>.png``."""
    import cv2

    for k, cam in enumerate(cams):
        # Camera-frame rays, shared by all table positions (float32 and built in row blocks to
        # bound memory: 1280x1024 pixels x 4 samples is 63 MB).
        ss = cfg.supersampling
        rays = np.empty((cam.height, cam.width, ss * ss, 3), dtype=np.float32)
        for r0 in range(0, cam.height, 128):
            rows = np.arange(r0, min(cam.height, r0 + 128))
            rays[rows] = pixel_rays(cam, rows, ss)
        folder = out / "multiview" / cam.name
        folder.mkdir(parents=True, exist_ok=True)
        for j, ang in enumerate(angles):
            img = render_view(cfg, spec, position_camera(cam, float(ang)), rays, np.random.default_rng([cfg.seed, 1, k, j]))
            path = folder / f"{j:04d}.png"
            with atomic_path(path, suffix=".png") as tmp:
                if not cv2.imwrite(str(tmp), img):
                    raise Espi3dError("could not write image", path)
            tick(f"multiview {cam.name} {j + 1}/{len(angles)}")
        del rays


def _write_espi(out: Path, cfg: RigConfig, spec, cams, iop, tick) -> None:
    """The speckle frames: ``espi/<camera>.h5`` (S, N, H, W) uint8, or one PNG per frame."""
    import cv2
    import h5py

    S = len(iop)
    espi_dir = out / "espi"
    espi_dir.mkdir(exist_ok=True)
    for k, cam in enumerate(cams):
        gen = EspiCamera(cfg, spec, cam, k)
        shape = (S, cfg.phase_steps, cam.height, cam.width)
        if cfg.espi_format == "h5":
            target = espi_dir / f"{cam.name}.h5"
            with atomic_path(target, suffix=".h5") as tmp:
                with h5py.File(tmp, "w") as f:
                    ds = f.create_dataset("frames", shape=shape, dtype=np.uint8, chunks=(1,) + shape[1:],
                                          track_times=False)
                    for s in range(S):
                        ds[s] = gen.frames(s, float(iop[s]))
                        tick(f"espi {cam.name} state {s + 1}/{S}")
        else:
            folder = espi_dir / cam.name
            folder.mkdir(parents=True, exist_ok=True)
            for s in range(S):
                fr = gen.frames(s, float(iop[s]))
                for h in range(cfg.phase_steps):
                    path = folder / f"{s:05d}_{h + 1}.png"
                    with atomic_path(path, suffix=".png") as tmp:
                        if not cv2.imwrite(str(tmp), fr[h]):
                            raise Espi3dError("could not write image", path)
                tick(f"espi {cam.name} state {s + 1}/{S}")
        del gen


def _write_truth(out: Path, cfg: RigConfig, spec, cams, angles, time_s, iop, tick) -> None:
    """``truth/``: cameras, surface mesh, labelled scene mesh, the displacement field on the surface, rig.json."""
    import h5py

    truth = out / "truth"
    truth.mkdir(exist_ok=True)
    save_cameras(truth / "cameras.json", cams, frame="world", pose="measuring position (table angle 0)")
    v, n, f = specimen_mesh(spec, cfg.truth_spacing_mm)
    write_ply(truth / "shape.ply", v, f, normals=n)
    # The material of every surface the cameras may see: what the shell/mount cut is scored on.
    v, n, f, mat = scene_mesh(spec, cfg.truth_spacing_mm)
    write_ply(truth / "scene.ply", v, f, extra={"material": mat, "specimen": (mat == MATERIAL_PAINT).astype(np.uint8)})
    pts, nrm = sample_surface(spec, cfg.truth_spacing_mm)
    U = unit_field(spec, pts)
    S = len(time_s)
    with atomic_path(truth / "displacement.h5", suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as h:
            h.create_dataset("points_mm", data=pts, track_times=False)
            h.create_dataset("normals", data=nrm, track_times=False)
            ds = h.create_dataset("u_nm", shape=(S, len(pts), 3), dtype=np.float32, chunks=(1, len(pts), 3),
                                  track_times=False)
            for s in range(S):
                ds[s] = displacement(cfg, pts, float(iop[s]), specimen=spec, unit=U).astype(np.float32)
            h.create_dataset("time_s", data=time_s, track_times=False)
            h.create_dataset("iop_mmhg", data=iop, track_times=False)
            h.attrs["units"] = "points_mm: mm (world frame); u_nm: nm"
            h.attrs["config_json"] = json.dumps(cfg.to_dict())
    tick("truth displacement")
    u_end = displacement(cfg, pts, float(iop.max()), specimen=spec, unit=U)
    atomic_write_text(truth / "rig.json", json.dumps(_rig_record(cfg, spec, cams, angles, iop, u_end), indent=1))
    tick("truth")


def _rig_record(cfg: RigConfig, spec, cams, angles, iop, u_end) -> dict:
    """``truth/rig.json``: everything needed to evaluate the rig's truth anywhere."""
    aim_z = spec.aim_z_mm if cfg.aim_z_mm is None else cfg.aim_z_mm
    distance = float(np.linalg.norm(cams[0].center_mm - [0.0, 0.0, aim_z]))
    return {
        "version": __version__,
        "simulator": "espi3d.rig",
        "config": cfg.to_dict(),
        "seed": cfg.seed,
        "specimen": {
            "name": spec.name,
            "primitives": [{"kind": p.kind, "params": list(p.params), "material": p.material, "specimen": p.specimen}
                           for p in spec.primitives],
            "features": spec.features,
            "shell_center_mm": list(spec.shell_center_mm),
            "shell_radius_mm": spec.shell_radius_mm,
            "base_angle_deg": math.degrees(spec.base_angle_rad),
            "plate_z_mm": spec.plate_z_mm,
            "marker_radius_mm": spec.marker_radius_mm,
            "cross_half_width_mm": spec.cross_half_width_mm,
        },
        "markers_mm": {k: v.tolist() for k, v in spec.markers_mm.items()},
        "cameras": {
            "distance_mm": distance,
            "aim_z_mm": aim_z,
            "focal_px": [c.params[0] for c in cams],
            "mm_per_px_at_aim": distance / cams[0].params[0],
        },
        "noise": {
            "image_read_noise_dn": cfg.image_read_noise_dn,
            "image_full_well_e": cfg.image_full_well_e,
            "espi_intensity_noise_dn": cfg.intensity_noise_dn,
            "decorrelation_per_um": cfg.decorrelation_per_um,
        },
        "displacement": {
            "amplitude_nm": amplitude_nm(cfg),
            "max_abs_u_nm_end": float(np.max(np.linalg.norm(u_end, axis=1))),
            "load_factor": load_factor(cfg, iop).tolist(),
            "call": "espi3d.rig.true_displacement(rig_json_path_or_dict_or_config, points_mm, state)",
        },
        "table_angles_deg": table_angles_deg(cfg).tolist(),
        "multiview_cam_from_world": {
            cam.name: [
                {"table_angle_deg": float(a), "rotation": (pc := position_camera(cam, float(a))).rotation.tolist(),
                 "translation_mm": pc.translation_mm.tolist()}
                for a in angles
            ]
            for cam in cams
        },
    }
