"""The report stage (``espi3d report``): ``results/report/index.html`` and the figures as PNG.

:func:`run_report` reads the results once (:func:`espi3d.report.payload.collect`), draws the
static figures (:func:`espi3d.report.figureset.make_figures`), writes each as PNG into
``results/report/`` and the self-contained page ``results/report/index.html`` last, every file
atomically, so an ``index.html`` under its name is always a finished report.
"""

from __future__ import annotations

import io
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import StageError
from ..io import atomic_write_text

log = logging.getLogger(__name__)

__all__ = ["ReportConfig", "run_report", "report_path", "report_regions", "report_inputs", "report_outputs"]


@dataclass(frozen=True)
class ReportConfig:
    """Options of the report."""

    display_vertices: int = 20000
    """Vertices of the simplified mesh the page shows (the data files keep every vertex)."""
    display_states: int = 120
    """States the page's slider steps through, evenly spread with the first, the last and the shown one
    (the curves keep every state): a long test's page and memory stay those of a short one."""
    field: str = "abs"
    """Field shown first: abs, normal, inplane, x, y, z, sigma, tuple_size, strain_max, ... or texture."""
    state: int | None = None
    """State shown first and drawn in the static figures; default the state of highest IOP."""
    camera: str | None = None
    """Camera of Fig. 7a and of the field over an image; default the first."""
    view_deg: tuple[float, float] = (35.0, -60.0)
    """Elevation and azimuth of the static 3D views, degrees."""
    figure_dpi: int = 300
    """Resolution of the PNG figures written beside the page (the page embeds them at 110 dpi)."""
    formats: str = "png"
    """Formats of the figure files beside the page, comma-separated: png, svg, pdf."""
    apex_radius_mm: float = 2.0
    """Radius of the apex / optic-nerve-head region about the shell's axis."""
    limbus_width_mm: float = 1.5
    """Radial width of the limbus ring inside the covered rim."""
    band_edges_mm: tuple[float, ...] = (0.0, 3.0, 6.0, 9.0, 12.0)
    """Edges of the geodesic distance bands."""
    band_origin_mm: tuple[float, ...] = ()
    """x, y, z of the point the bands are measured from (the nearest covered vertex); empty: the apex."""
    polygon_world_mm: tuple[float, ...] = ()
    """A region: polygon x1, y1, x2, y2, ... in world mm, seen along the shell's axis (empty: none)."""
    polygon_image_px: tuple[float, ...] = ()
    """A region: polygon x1, y1, ... in pixels (x = column) on the image of ``polygon_camera``."""
    polygon_camera: str | None = None
    """Camera of ``polygon_image_px``; default the first."""
    evaluate: bool = True
    """For a simulated experiment, include the accuracy table of ``espi3d evaluate``."""

    def __post_init__(self):
        if self.display_vertices < 100:
            raise ValueError(f"display_vertices must be >= 100, got {self.display_vertices}")
        if self.display_states < 2:
            raise ValueError(f"display_states must be >= 2, got {self.display_states}")
        from .payload import FIELDS

        if self.field not in FIELDS:
            raise ValueError(f"field must be one of {', '.join(FIELDS)}, got {self.field!r}")
        for name in ("polygon_world_mm", "polygon_image_px"):
            v = getattr(self, name)
            if v and (len(v) % 2 or len(v) < 6):
                raise ValueError(f"{name} must be x, y pairs of at least 3 corners, got {len(v)} numbers")
        if self.band_origin_mm and len(self.band_origin_mm) != 3:
            raise ValueError(f"band_origin_mm must be x, y, z, got {self.band_origin_mm!r}")
        bad = [f for f in self.format_list if f not in ("png", "svg", "pdf")]
        if bad or not self.format_list:
            raise ValueError(f"formats must be a comma-separated list of png, svg, pdf, got {self.formats!r}")

    @property
    def format_list(self) -> tuple[str, ...]:
        """The figure formats as a tuple."""
        return tuple(f.strip().lower() for f in self.formats.split(",") if f.strip())


def report_regions(results, config: ReportConfig) -> dict:
    """The named regions of the report's curves: apex, limbus, bands and the user's polygons."""
    from ..figures._common import map_axis
    from ..regions import polygon_image, polygon_world, standard_regions

    covered = (results.tuple_size >= 3) & results.shell  # the specimen, not its mount
    out = standard_regions(results.points_mm, results.faces, results.normals, covered,
                           apex_radius_mm=config.apex_radius_mm, limbus_width_mm=config.limbus_width_mm,
                           band_edges_mm=config.band_edges_mm, band_origin_mm=config.band_origin_mm or None)
    if config.polygon_world_mm:
        poly = np.reshape(config.polygon_world_mm, (-1, 2))
        # the polygon is drawn looking down the shell's axis, as on the report's 2D maps
        out["polygon (world)"] = polygon_world(results.points_mm, poly, axis=map_axis(results.normals),
                                               normals=results.normals) & covered
    if config.polygon_image_px:
        from .figureset import camera_arrays

        cam = config.polygon_camera or results.camera_names[0]
        if cam not in results.camera_names:
            raise StageError(f"no camera {cam!r} (cameras: {', '.join(results.camera_names)})", results.paths["displacement"])
        c = camera_arrays(results, cam, 0)
        out[f"polygon ({cam})"] = polygon_image(c["pixels_xy"], c["seen"], np.reshape(config.polygon_image_px, (-1, 2))) & covered
    return {k: m for k, m in out.items() if m.any()}


def _is_current(out: Path, results_dir: Path, config: ReportConfig) -> bool:
    """The page is newer than the results it shows and was made with these options."""
    if not out.is_file():
        return False
    inputs = [results_dir / "displacement.h5", results_dir / "strain.h5"]
    if any(p.exists() and p.stat().st_mtime >= out.stat().st_mtime for p in inputs):
        return False
    made = _json_file(out.parent / "report.json") or {}
    return made.get("config") == json.loads(json.dumps(asdict(config)))


def report_path(results_dir) -> Path:
    """``<results>/report/index.html``."""
    return Path(results_dir) / "report" / "index.html"


def _json_file(p: Path):
    try:
        return json.loads(p.read_text()) if p.is_file() else None
    except json.JSONDecodeError:
        return None


def _cameras(results) -> dict:
    """The measuring cameras: results/cameras.json, else those the matching stage used (``matching.h5``)."""
    if results.cameras:
        return results.cameras
    src = results.attrs.get("sources_json")
    path = Path(src["matching"]) if isinstance(src, dict) and src.get("matching") else None
    if path is None or not path.is_file():
        return {}
    import h5py

    from ..camera import Camera

    with h5py.File(path, "r") as f:
        text = f.attrs.get("cameras_json")
    try:
        return {k: Camera.from_dict(k, v) for k, v in json.loads(text).items()} if text else {}
    except (ValueError, KeyError, TypeError):
        return {}


def _sections(exp, results, evaluation) -> list:
    from .page import table

    out = []
    meta = [("experiment", str(exp.root)), ("results", str(results.results_dir)),
            ("states", results.n_states), ("vertices", results.n_vertices),
            ("time", f"{results.time_s[0]:.2f} to {results.time_s[-1]:.2f} s"),
            ("IOP", f"{np.min(results.iop_mmhg):.2f} to {np.max(results.iop_mmhg):.2f} mmHg"),
            ("cameras", ", ".join(results.camera_names)), ("wavelength", f"{results.wavelength_nm:g} nm")]
    for k in ("specimen", "name"):
        if exp.toml.get(k):
            meta.insert(0, (k, exp.toml[k]))
    out.append(("Experiment", table(meta)))
    a = results.attrs
    cov = a.get("coverage_json")
    if isinstance(cov, dict):
        # measured (a tuple and a displacement in some state), and with a tuple alone
        entries = [(w, c) for w, c in cov.items() if isinstance(c, dict) and "coverage_pct" in c]
        entries += [(f"{w}, with a tuple", c) for w, c in (cov.get("with_tuple") or {}).items()
                    if isinstance(c, dict) and "coverage_pct" in c]
        rows = [(w, c["coverage_pct"], c.get("coverage_4_pct", np.nan), c.get("coverage_3_pct", np.nan))
                for w, c in entries]
        out.append(("Coverage", table(rows, ("weighting", "3- or 4-tuple (%)", "4-tuple (%)", "3-tuple (%)"))))
    cons = a.get("consistency_json")
    if isinstance(cons, dict):
        ok = bool(cons.get("ok", True))
        flags = cons.get("flags", [])
        body = (f'<p class="{"flag-ok" if ok else "flag-bad"}">{"consistent" if ok else "INCONSISTENT"}'
                f'{": " + "; ".join(map(str, flags)) if flags else ", no flags raised"}</p>')
        body += table([(k, v) for k, v in cons.items() if isinstance(v, (int, float)) and not isinstance(v, bool)])
        out.append(("Consistency flags", body))
    summ = _json_file(Path(results.results_dir) / "shape" / "summary.json")
    if summ and isinstance(summ.get("gcp"), dict):
        g = summ["gcp"]
        rows = [(k, 1e3 * v) for k, v in sorted(g.get("residuals_mm", {}).items())]
        rows.append(("RMS", 1e3 * g.get("rms_residual_mm", np.nan)))
        body = table(rows, ("marker", "residual (um)"))
        body += table([(k, v) for k, v in sorted(g.get("reprojection_px_measuring_per_camera", {}).items())],
                      ("camera", "GCP reprojection, measuring position (px)"))
        out.append(("Ground control points", body))
    cams = _cameras(results)
    if cams:
        rows = []
        for name, c in cams.items():
            d = c.to_dict()
            rows.append((name, d.get("model", ""), d.get("width", ""), d.get("height", ""),
                         ", ".join(f"{p:.6g}" for p in d.get("params", []))))
        out.append(("Camera intrinsics", table(rows, ("camera", "model", "width (px)", "height (px)", "parameters (px, -)"))))
    if evaluation:
        keys = ("coverage_pct", "coverage_4_pct", "rms_normal_nm", "rms_inplane_nm", "rms_abs_nm", "rms_vector_nm",
                "worst_state_rel_err_pct", "sigma_coverage_pct", "sigma2_coverage_pct")
        body = table([(k, evaluation[k]) for k in keys if k in evaluation], ("figure", "value"))
        rows = [(s["state"], s.get("mean_abs_true_nm", np.nan), s.get("rms_abs_nm", np.nan), s.get("rms_normal_nm", np.nan),
                 s.get("rms_inplane_nm", np.nan), s.get("limit_nm", np.nan), "yes" if s.get("pass") else "no")
                for s in evaluation.get("states", []) if not s.get("reference")]
        body += table(rows, ("state", "mean |u| true (nm)", "RMS abs (nm)", "RMS normal (nm)", "RMS in-plane (nm)",
                             "limit (nm)", "within"))
        out.append(("Accuracy against the simulation's truth (espi3d evaluate)", body))
    return out


_PAGE_DPI = 110
"""Resolution of the figures embedded in the page (readable on screen, small)."""


def _png(fig, dpi) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def report_inputs(exp, results_dir, **_files) -> list[Path]:
    """The files a report is made from (those present): results, phase maps, shape, truth."""
    r = Path(results_dir)
    paths = [r / "displacement.h5", r / "strain.h5", r / "cameras.json", r / "shape" / "mesh.ply",
             r / "shape" / "summary.json", *sorted((r / "phase").glob("*.h5"))]
    truth = getattr(exp, "truth_dir", None)
    if truth is not None:
        paths += [Path(truth) / "rig.json", Path(truth) / "shape.ply"]
    return [p for p in paths if p.is_file()]


def report_outputs(exp, results_dir, **_files) -> list[Path]:
    """The page (the figures beside it are rewritten with it)."""
    return [report_path(results_dir)]


try:  # the stage records of espi3d run (espi3d.records); a plain runner without them
    from ..records import recorded as _recorded
except ImportError:  # pragma: no cover
    def _recorded(stage, *, inputs, outputs):
        def deco(fn):
            fn.stage_inputs, fn.stage_outputs = inputs, outputs
            return fn
        return deco


@_recorded("report", inputs=report_inputs, outputs=report_outputs)
def run_report(experiment, results_dir=None, config: ReportConfig = ReportConfig(), *, overwrite: bool = False,
               progress=None, evaluation: dict | None = None) -> Path:
    """Write ``results/report/index.html`` (and the figures) for an experiment's results.

    Parameters
    ----------
    experiment : Experiment
        The experiment (metadata, and ``truth/`` for a simulated one).
    results_dir : str or Path, optional
        The results folder (default the experiment's).
    config : ReportConfig
    overwrite : bool
        Rewrite a report that is newer than ``displacement.h5`` (and ``strain.h5``).
    progress : callable, optional
        ``progress(fraction, message)``.
    evaluation : dict, optional
        The result of :func:`espi3d.evaluate.evaluate` when already computed (``espi3d demo``).

    Returns
    -------
    Path
        The page.
    """
    from ..experiment import Experiment, load_experiment
    from ..results import load_results
    from .figureset import make_figures
    from .page import page_data, render_page
    from .payload import collect

    exp = experiment if isinstance(experiment, Experiment) else load_experiment(experiment, results_dir=results_dir)
    results_dir = Path(results_dir) if results_dir is not None else Path(exp.results_dir)
    out = report_path(results_dir)
    if not overwrite and _is_current(out, results_dir, config):
        log.info("report is current: %s", out)
        return out
    say = progress or (lambda f, m="": None)
    t0 = time.perf_counter()
    with load_results(results_dir) as r:
        if r.n_states < 1:
            raise StageError("no states in displacement.h5", results_dir / "displacement.h5")
        state = int(np.argmax(r.iop_mmhg)) if config.state is None else config.state
        if not -r.n_states <= state < r.n_states:
            raise StageError(f"state {state} out of range 0..{r.n_states - 1}", r.paths["displacement"])
        state %= r.n_states
        camera = config.camera or r.camera_names[0]
        if camera not in r.camera_names:
            raise StageError(f"no camera {camera!r} (cameras: {', '.join(r.camera_names)})", r.paths["displacement"])
        truth = exp.truth_dir
        if evaluation is None and config.evaluate and truth is not None and (Path(truth) / "displacement.h5").is_file():
            # before the page's data are read, so that its memory and the evaluation's do not add up
            say(0.0, "evaluating against the truth")
            from ..evaluate import evaluate

            evaluation = evaluate(exp, results_dir)
            # kept beside the page: espi3d demo prints these figures without evaluating again
            atomic_write_text(out.parent / "evaluation.json", json.dumps(evaluation, indent=1, default=str))
        say(0.02, "regions")
        regions = report_regions(r, config)
        say(0.05, "reading the states")
        data = collect(r, regions, display_vertices=config.display_vertices, display_states=config.display_states,
                       keep_states=(state,),
                       progress=lambda f, m="": say(0.05 + 0.55 * f, m))
        say(0.7, "figures")
        figs = make_figures(r, data, state=state, camera=camera, view=config.view_deg, truth_dir=truth)
        from ..figures import save_figure

        embedded = {}
        for name, (fig, caption) in figs.items():
            written = save_figure(fig, out.parent / name, config.format_list, dpi=config.figure_dpi)
            # the page shows the figures at screen resolution; a file at or below it is reused
            png = next((p for p in written if p.suffix == ".png"), None)
            small = png is not None and config.figure_dpi <= _PAGE_DPI
            embedded[name] = (png.read_bytes() if small else _png(fig, _PAGE_DPI), caption)
        say(0.9, "page")
        from .data import grey01

        try:
            blob = page_data(data, initial_state=state, initial_field=config.field, grey=grey01(r))
        except ValueError as exc:  # a strain field without strain.h5, the texture without a textured mesh
            raise StageError(str(exc), r.paths["displacement"]) from None
        title = f"espi3d report: {exp.toml.get('name') or exp.root.name}"
        text = render_page(title=title, data_json=blob, figures=embedded, sections=_sections(exp, r, evaluation))
    atomic_write_text(out, text)
    atomic_write_text(out.parent / "report.json", json.dumps({
        "config": asdict(config), "state": state, "camera": camera, "display_vertices": len(data.mesh.points_mm),
        "bytes": out.stat().st_size, "seconds": time.perf_counter() - t0, "figures": sorted(figs)}, indent=1))
    say(1.0, f"{out.stat().st_size / 1e6:.1f} MB")
    return out

