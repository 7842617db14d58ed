"""The strain stage: ``results/displacement.h5`` -> ``results/strain.h5`` (``espi3d strain``).

Reads the displacement by chunks of states (never whole) and builds the gauge operator of the
mesh (:func:`espi3d.strain.core.build_gauge_operator`) one block of vertices at a time, applying
each block to every state before the next, so memory is set by ``block_vertices`` and
``chunk_mb``, not by the mesh or the number of states (each row is the whole operator's: the
results do not depend on the block). The support of the fits is the set of vertices with a
displacement in *every* state, so one operator serves all states; a vertex measured in some
states only (a 4-tuple rejected in one state) still gets a strain from its neighbours but does
not enter their fits. The support points' displacement of every state is read once for all the
blocks; each block serves a batch of states in one fused pass
(:func:`espi3d.strain.core.gauge_strain_states`, bit for bit the per-state fit), and its chunks
are rounded, shuffled and deflated on two threads.

Stored: ``E``, ``E_sigma``, ``principal``, ``principal_sigma`` (rounded, shuffle + deflate:
:data:`espi3d.results.ROUNDING`, docs/results-format.md); the principal direction, area change,
equivalent strain and maximum shear are functions of ``E`` and ``basis`` that the results API
derives on reading (:func:`espi3d.results.derive_strain`).

The strain sigma is the displacement sigma propagated through the fit, with the variance
multiplied by each gauge's factor for the errors' spatial correlation (the phase filter's
footprint; its length measured from the last state's 4-tuple residuals, attribute
``noise_correlation_mm``) and, with ``bias_check``, the smoothing bias added where the fit over
half the gauge's area disagrees (:func:`espi3d.strain.core.add_smoothing_bias`).

The default gauge radius is chosen by measurement on the virtual rig (error against the true
strain against the gauge, docs/strain.md): the noise part of the error falls with the radius and
the smoothing part grows, and 1.0 mm is the smallest radius that keeps the max principal strain
well within 10 % of its RMS. The adaptive gauge (``min_gauge_mm``) measured no better on the
default sclera and cornea, so it is off by default.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..errors import StageError
from ..io import atomic_path
from ..records import recorded
from ..results import GZIP_LEVEL, STORED_STRAIN_FIELDS, create_compact, round_for_storage
from .core import (build_gauge_operator, correlation_factor, gauge_strain_states, gauge_support, half_gauge_support,
                   remove_rigid_body, residual_correlation_length, select_gauge)

__all__ = ["StrainConfig", "run_strain", "strain_inputs", "strain_outputs", "STRAIN_UNITS"]

log = logging.getLogger(__name__)

STRAIN_UNITS = {
    "basis": "unit vectors e1, e2, world frame (e1 x e2 = vertex normal)",
    "E": "1 (Green-Lagrange E11, E22, E12 in basis)",
    "E_sigma": "1",
    "principal": "1 (max, min principal Green-Lagrange strain)",
    "principal_sigma": "1",
    "direction_max": "unit vector, world frame",
    "area_change": "1 (J - 1)",
    "equivalent": "1 (von Mises, incompressible membrane)",
    "max_shear": "1 ((E1 - E2) / 2)",
    "n_gauge": "count",
    "gauge_mm": "mm",
    "gauge_radius_mm": "mm",
    "time_s": "s",
    "iop_mmhg": "mmHg",
}


@dataclass(frozen=True)
class StrainConfig:
    """Options of the strain stage."""

    gauge_mm: float = 1.0
    """Gauge radius in the tangent plane, mm (the least-squares fit's neighbourhood)."""
    target_points: int = 64
    """Support points per gauge: denser meshes are subsampled to about this many."""
    min_points: int = 10
    """Fewer support points in a gauge: no strain there (NaN)."""
    max_normal_angle_deg: float = 20.0
    """Neighbours whose normal is farther from the centre's are left out of its gauge."""
    min_isotropy: float = 0.1
    """Smallest ratio of the gauge's two principal second moments (rejects strip gauges)."""
    height_term: bool = True
    """Fit the normal-offset term too (exact for affine fields on curved surfaces)."""
    min_gauge_mm: float = 0.0
    """Adaptive gauge: the smallest radius, mm; radii from ``gauge_mm`` down in steps of sqrt 2
    are chosen per vertex by the intersection of confidence intervals on the state of the
    largest deformation (0: one gauge, ``gauge_mm``, everywhere)."""
    ici_threshold: float = 2.0
    """Adaptive gauge: half-width of the confidence intervals, in sigmas of the strain."""
    noise_correlation_mm: float | None = None
    """Correlation length of the displacement errors (Gaussian), mm, for the strain sigma
    (:func:`~espi3d.strain.core.correlation_factor`): None measures it from the 4-tuples'
    residual field of the last state (:func:`~espi3d.strain.core.residual_correlation_length`;
    the phase filter's window on the surface); 0 takes the errors as independent, which makes
    the sigma too small wherever support points are closer than the filter's footprint."""
    bias_check: bool = True
    """Add the gauge's smoothing bias to the strain sigma where the fit over half the gauge's
    area (radius / sqrt 2, the same support points) differs from it by more than ``bias_z`` of
    the difference's sigma (:func:`~espi3d.strain.core.smoothing_bias_variance`): the strain is
    not changed, its sigma says where the gauge smooths a feature. One gauge radius only (the
    adaptive gauge chooses its radii by the same comparison); costs a second fit."""
    bias_z: float = 2.0
    """Threshold of that comparison, in sigmas of the difference."""
    remove_rigid_body: bool = False
    """Remove each state's least-squares rigid-body motion before the fit (strain is invariant)."""
    chunk_mb: float = 256.0
    """Displacement read per chunk of states, MB (float32 u and sigma); also the most that the
    support points' displacement of every state is held in memory (else in a temporary file
    beside the output) and four times the results of a batch of states."""
    block_vertices: int = 65536
    """Vertices per block of the gauge operator, built and applied to every state before the
    next (memory ~8 kB per vertex at 64 support points while a block is built: 0.5 GB per block
    of 65536; the whole operator of the 1.2 M-vertex sclera took 6 GB). The results do not
    depend on it."""
    workers: int = 1
    """Threads of the KD-tree queries."""

    def __post_init__(self):
        if not self.gauge_mm > 0:
            raise ValueError(f"gauge_mm must be > 0, got {self.gauge_mm}")
        if self.min_points < 4:
            raise ValueError(f"min_points must be >= 4 (four unknowns per fit), got {self.min_points}")
        if self.target_points < self.min_points:
            raise ValueError(f"target_points must be >= min_points, got {self.target_points}")
        if not 0.0 <= self.min_gauge_mm <= self.gauge_mm:
            raise ValueError(f"min_gauge_mm must be in [0, gauge_mm], got {self.min_gauge_mm}")
        if not self.bias_z > 0:
            raise ValueError(f"bias_z must be > 0, got {self.bias_z}")
        if not self.ici_threshold > 0:
            raise ValueError(f"ici_threshold must be > 0, got {self.ici_threshold}")
        if self.noise_correlation_mm is not None and not self.noise_correlation_mm >= 0:
            raise ValueError(f"noise_correlation_mm must be >= 0 or None, got {self.noise_correlation_mm}")
        if self.block_vertices < 1:
            raise ValueError(f"block_vertices must be >= 1, got {self.block_vertices}")

    def radii_mm(self) -> list[float]:
        """The candidate gauge radii, largest first (one without ``min_gauge_mm``)."""
        radii = [float(self.gauge_mm)]
        while self.min_gauge_mm > 0 and radii[-1] / math.sqrt(2.0) >= self.min_gauge_mm * (1 - 1e-9):
            radii.append(radii[-1] / math.sqrt(2.0))
        return radii


# options that do not change the written numbers
_RUN_ONLY = ("chunk_mb", "block_vertices", "workers")


def _result_config(config: StrainConfig) -> dict:
    return {k: v for k, v in dataclasses.asdict(config).items() if k not in _RUN_ONLY}


def strain_inputs(exp, results_dir: Path, **_files) -> list[Path]:
    """``results/displacement.h5``."""
    return [Path(results_dir) / "displacement.h5"]


def strain_outputs(exp, results_dir: Path, **_files) -> list[Path]:
    """``results/strain.h5``."""
    return [Path(results_dir) / "strain.h5"]


def _is_complete(path: Path, config: StrainConfig, n_vertices: int | None = None) -> bool:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            same = json.loads(f.attrs.get("config_json", "null")) == _result_config(config)
            n_ok = n_vertices is None or f["basis"].shape[0] == n_vertices
            return int(f.attrs.get("complete", 0)) == 1 and same and n_ok
    except (OSError, ValueError, KeyError):
        return False


@recorded("strain", inputs=strain_inputs, outputs=strain_outputs)
def run_strain(
    experiment,
    results_dir: Path | None = None,
    config: StrainConfig = StrainConfig(),
    *,
    overwrite: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """Surface strain of every vertex and state over a gauge -> ``results/strain.h5``.

    Parameters
    ----------
    experiment : Experiment
        The experiment (its ``root`` for the stage record, its ``results_dir`` when
        ``results_dir`` is None). The call writes ``results/.stages/strain.json``.
    results_dir : Path, optional
        Folder with ``displacement.h5``; ``strain.h5`` is written beside it.
    config : StrainConfig, optional
    overwrite : bool, optional
        Recompute even if a complete ``strain.h5`` made with the same options exists (one made
        with other options is always recomputed).
    progress : callable, optional
        ``progress(fraction, message)``.

    Returns
    -------
    Path
        ``strain.h5``: ``basis`` (N, 2, 3) f4, ``E``/``E_sigma`` (S, N, 3) f4, ``principal``/
        ``principal_sigma`` (S, N, 2) f4 (rounded: docs/results-format.md), ``n_gauge`` (N,) i4,
        ``gauge_radius_mm`` (N,) f4, ``time_s``, ``iop_mmhg`` (S,) f8; attributes ``gauge_mm``,
        ``rigid_body_removed``, ``units_json``, ``config_json``, ``version``, ``complete`` = 1
        (see docs/strain.md).

    Raises
    ------
    StageError
        No or an incomplete ``displacement.h5``, or one without the datasets needed.
    """
    import h5py

    if results_dir is None:
        if experiment is None:
            raise ValueError("give an experiment or a results_dir")
        results_dir = experiment.results_dir
    results_dir = Path(results_dir)
    src = results_dir / "displacement.h5"
    out_path = results_dir / "strain.h5"
    report = progress or (lambda frac, msg: None)
    with _open_displacement(src, h5py) as fin:
        pts = fin["points_mm"][...].astype(np.float64)
        n_p = len(pts)
        if out_path.exists() and not overwrite and _is_complete(out_path, config, n_p):
            log.info("%s exists with these options; skipping (overwrite=True recomputes)", out_path)
            return out_path
        du, dsg = fin["u_nm"], fin["sigma_nm"]
        n_s = du.shape[0]
        if du.shape != (n_s, n_p, 3) or dsg.shape != du.shape:
            raise StageError(f"u_nm {du.shape} / sigma_nm {dsg.shape} do not match {n_p} vertices", src)
        cs = int(max(1, min(n_s, config.chunk_mb * 1e6 // (n_p * 3 * 4 * 2))))
        report(0.0, "strain: coverage of the states")
        adaptive = len(config.radii_mm()) > 1
        finite_all, finite_any, peak = _measured_vertices(du, fin["tuple_size"][...] if "tuple_size" in fin else None, cs,
                                                          peak_state=adaptive)
        normals = fin["normals"][...].astype(np.float64)
        radius = config.gauge_mm
        if adaptive:
            report(0.03, f"strain: gauge radii chosen on state {peak}")
            radius = _adaptive_radius(pts, normals, du[peak].astype(np.float64), dsg[peak].astype(np.float64),
                                      finite_all, finite_any, config)
        report(0.05, "strain: gauge support")
        plan = gauge_support(pts, radius, support_mask=finite_all, centre_mask=finite_any,
                             target_points=config.target_points, workers=config.workers)
        correlation = _noise_correlation(fin, pts, config, float(np.max(radius)))
        areas = fin["vertex_area_mm2"][...] if "vertex_area_mm2" in fin else None
        weights = None if areas is None else np.where(finite_all, areas, 0)
        with atomic_path(out_path, suffix=".h5") as tmp:
            with h5py.File(tmp, "w") as out:
                _write_strain(out, fin, plan, pts, normals, radius, finite_all, finite_any, weights, config, cs, report,
                              correlation, folder=results_dir)
                if adaptive:
                    out.attrs["gauge_selection_state"] = int(peak)
                out.attrs["source"] = str(src)
                out.attrs["complete"] = 1
    report(1.0, "strain done")
    return out_path


def _open_displacement(src: Path, h5py):
    """``displacement.h5`` opened and checked (one-line errors naming it)."""
    if not src.is_file():
        raise StageError("no displacement.h5 (run espi3d displacement first)", src)
    try:
        fin = h5py.File(src, "r")
    except OSError as exc:
        raise StageError(f"cannot read ({exc})", src) from None
    missing = [k for k in ("points_mm", "normals", "u_nm", "sigma_nm", "time_s", "iop_mmhg") if k not in fin]
    if missing:
        fin.close()
        raise StageError(f"missing dataset(s) {', '.join(missing)}", src)
    if int(fin.attrs.get("complete", 0)) != 1:
        fin.close()
        raise StageError("displacement.h5 is incomplete (attribute complete != 1); rerun the displacement stage", src)
    return fin


def _noise_correlation(fin, pts, config: StrainConfig, gauge_mm: float) -> float:
    """The displacement errors' correlation length, mm: the configured one, or measured from the
    last state's 4-tuple residuals (0, errors independent, where there are too few)."""
    if config.noise_correlation_mm is not None:
        return float(config.noise_correlation_mm)
    if "residual_chi2" not in fin or "residual_dof" not in fin:
        log.warning("strain: no residual_chi2 in displacement.h5; displacement errors taken as independent")
        return 0.0
    chi2 = fin["residual_chi2"][-1].astype(np.float64)
    chi2[fin["residual_dof"][-1] != 1] = np.nan
    length = residual_correlation_length(pts, chi2, max_lag_mm=gauge_mm)
    if length is None:
        log.warning("strain: too few 4-tuples to measure the noise correlation; displacement errors taken as "
                    "independent (the strain sigma is then too small)")
        return 0.0
    log.info("strain: displacement errors correlated over %.3g mm (4-tuple residuals)", length)
    return length


def _measured_vertices(du, tsize, cs: int, *, peak_state: bool = False) -> tuple[np.ndarray, np.ndarray, int | None]:
    """(N,) masks: a displacement in every state (the gauges' support) and in some state (their
    centres); with ``peak_state`` also the state of the largest mean ``|u|`` (else None), from the
    same read."""
    n_s, n_p = du.shape[:2]
    finite_all = np.ones(n_p, dtype=bool)
    finite_any = np.zeros(n_p, dtype=bool)
    mean_abs = np.zeros(n_s)
    for s0 in range(0, n_s, cs):
        u = du[s0:s0 + cs]
        fu = np.isfinite(u).all(axis=2)
        finite_all &= fu.all(axis=0)
        finite_any |= fu.any(axis=0)
        if peak_state:
            norm = np.linalg.norm(np.where(fu[..., None], u, 0.0), axis=2)
            mean_abs[s0:s0 + len(u)] = norm.sum(axis=1) / np.maximum(fu.sum(axis=1), 1)
    if tsize is not None:
        finite_all &= tsize >= 3
        finite_any &= tsize >= 3
    intermittent = int(finite_any.sum() - finite_all.sum())
    if finite_any.any() and intermittent > 0.2 * finite_any.sum():
        log.warning("%d of %d measured vertices lack a displacement in some state and are left out of every "
                    "gauge", intermittent, int(finite_any.sum()))
    return finite_all, finite_any, int(np.argmax(mean_abs)) if peak_state else None


def _operator_options(finite_all, finite_any, config: StrainConfig) -> dict:
    return dict(support_mask=finite_all, centre_mask=finite_any, target_points=config.target_points,
                min_points=config.min_points, max_normal_angle_deg=config.max_normal_angle_deg,
                min_isotropy=config.min_isotropy, height_term=config.height_term, workers=config.workers)


def _adaptive_radius(pts, normals, u, sg, finite_all, finite_any, config: StrainConfig) -> np.ndarray:
    """(N,) gauge radius of every vertex by :func:`espi3d.strain.core.select_gauge` on one state."""
    radius = select_gauge(pts, normals, np.where(np.isfinite(u), u, 0.0), np.where(np.isfinite(sg), sg, 0.0),
                          config.radii_mm(), threshold=config.ici_threshold,
                          **_operator_options(finite_all, finite_any, config))
    for r in config.radii_mm():
        log.info("strain: gauge %.3g mm at %.1f %% of the vertices", r,
                 100 * np.mean(radius[finite_any] == r) if finite_any.any() else 0.0)
    return radius


def _support_states(du, dsg, support, pts, weights, config: StrainConfig, cs: int, s0: int, s1: int,
                    rigid: list | None, dtype=np.float64):
    """(S', P, 3) displacement and sigma of the support points in states ``s0:s1``.

    Read by chunks of ``cs`` states; each state's rigid-body motion is removed over *all* its
    vertices first where asked (and recorded in ``rigid`` when it is a list), as the unblocked
    fit would.
    """
    n = s1 - s0
    u_sup = np.empty((n, len(support), 3), dtype)
    sg_sup = np.empty((n, len(support), 3), dtype)
    for c0 in range(s0, s1, cs):
        c1 = min(c0 + cs, s1)
        u = du[c0:c1]
        sg = dsg[c0:c1]
        for b in range(c1 - c0):
            ub = u[b].astype(np.float64)
            if config.remove_rigid_body:
                ub, R, t = remove_rigid_body(pts, ub, weights)
                if rigid is not None:
                    rigid.append({"state": c0 + b, "rotation": R.tolist(), "translation_nm": t.tolist()})
            u_sup[c0 - s0 + b] = ub[support]
            sg_sup[c0 - s0 + b] = sg[b][support]
    return u_sup, sg_sup


def _mb_bytes(mb: float) -> int:
    return int(mb * 1e6)


def _state_batches(n_s: int, block: int, chunk_mb: float) -> list[tuple[int, int]]:
    """Batches of states that one fused pass of a block of rows serves: the batch's four results
    (float32, 10 values per row) within a quarter of ``chunk_mb``, at most 32 states, and about
    equal so that no batch is a sliver."""
    most = int(max(1, min(n_s, 32, _mb_bytes(chunk_mb) // 4 // (block * 10 * 4))))
    n_b = -(-n_s // most)
    size = -(-n_s // n_b)
    return [(s0, min(s0 + size, n_s)) for s0 in range(0, n_s, size)]


class _SupportStore:
    """The support points' displacement and sigma of every state, by batch, (P, 3, S') each.

    Read from ``displacement.h5`` once for all the blocks of rows (the file is compressed: a
    read per block would decompress it once per block). Held in memory when it fits in
    ``chunk_mb``, else in an unnamed temporary file beside the output (mapped, deleted on
    close). float32 as stored in ``displacement.h5`` (exact), float64 once a rigid-body motion
    is removed.
    """

    def __init__(self, du, dsg, support, pts, weights, config: StrainConfig, cs: int, batches, folder: Path,
                 rigid: list):
        import tempfile

        dtype = np.float64 if config.remove_rigid_body else np.float32
        size = max(b - a for a, b in batches)
        shape = (len(batches), 2, len(support), 3, size)
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        self._file = None
        if nbytes <= _mb_bytes(config.chunk_mb):
            self.data = np.zeros(shape, dtype)
        else:
            self._file = tempfile.TemporaryFile(dir=folder, prefix=".strain-support-")
            self._file.truncate(nbytes)
            self.data = np.memmap(self._file, dtype=dtype, mode="r+", shape=shape)
        self.batches = batches
        for k, (s0, s1) in enumerate(batches):
            u, sg = _support_states(du, dsg, support, pts, weights, config, cs, s0, s1, rigid, dtype)
            self.data[k, 0, :, :, :s1 - s0] = u.transpose(1, 2, 0)
            self.data[k, 1, :, :, :s1 - s0] = sg.transpose(1, 2, 0)
            del u, sg

    def batch(self, k: int):
        """(u, sigma) of batch ``k``, (P, 3, S') each (padded to the largest batch with zeros)."""
        return self.data[k, 0], self.data[k, 1]

    def close(self) -> None:
        self.data = None
        if self._file is not None:
            self._file.close()


class _ChunkStates:
    """Writes a block of rows of every state to the (1, C, ...) chunks of the stored strain datasets.

    Blocks that cover whole chunks are rounded, shuffled and deflated on a thread pool
    (:func:`espi3d.h5chunks.encode_chunk`) and stored with ``write_direct_chunk``, as HDF5 itself
    would store them (the values read back are the same); other blocks go through h5py.
    """

    def __init__(self, dsets: dict, threads: int = 2):
        from concurrent.futures import ThreadPoolExecutor

        from ..h5chunks import available_codec, shuffle_deflate_level

        self.dsets = dsets
        self.codec = available_codec("auto")
        self.levels = {name: shuffle_deflate_level(ds) for name, ds in dsets.items()}
        self.pool = ThreadPoolExecutor(max(int(threads), 1), thread_name_prefix="strain-chunks")

    def close(self) -> None:
        self.pool.shutdown(wait=True)

    def write(self, name: str, s0: int, r0: int, values: np.ndarray) -> None:
        """``ds[s0:s0 + S', r0:r0 + B] = round_for_storage(values)`` for values (S', B, ...)."""
        from ..h5chunks import encode_chunk

        ds = self.dsets[name]
        n_c = ds.chunks[1]
        r1 = r0 + values.shape[1]
        if r0 % n_c or (r1 % n_c and r1 != ds.shape[1]):
            ds[s0:s0 + len(values), r0:r1] = round_for_storage(values, name)
            return
        level, fill = self.levels[name], ds.fillvalue

        def encode(key):
            b, c0 = key
            block = round_for_storage(values[b, c0:c0 + n_c], name)
            if len(block) < n_c:  # at the dataset's edge: HDF5 pads with the fill value
                full = np.full((n_c,) + block.shape[1:], fill, dtype=block.dtype)
                full[:len(block)] = block
                block = full
            return encode_chunk(block[None], level, self.codec)

        keys = [(b, c0) for b in range(len(values)) for c0 in range(0, values.shape[1], n_c)]
        for w0 in range(0, len(keys), 8):  # a few chunks in flight: their bytes are not all held
            window = keys[w0:w0 + 8]
            for (b, c0), data in zip(window, self.pool.map(encode, window)):
                ds.id.write_direct_chunk((s0 + b, r0 + c0, 0), data)


def _write_strain(out, fin, plan, pts, normals, radius, finite_all, finite_any, weights, config: StrainConfig,
                  cs: int, report, correlation_mm: float = 0.0, folder: Path | None = None) -> None:
    """Every state's gauge strain into the open ``strain.h5``, by blocks of vertices.

    The gauge operator is built for one block of ``config.block_vertices`` rows at a time and
    applied to every state before the next block (each row is the same as in the whole
    operator, so the results do not depend on the block), a batch of states at a time in one
    fused pass (:func:`espi3d.strain.core.gauge_strain_states`). The fits read only the support
    points' displacement, gathered once for all the blocks (:class:`_SupportStore`).
    """
    du, dsg = fin["u_nm"], fin["sigma_nm"]
    n_s, n_p = du.shape[:2]
    chunks_n = int(max(1, min(n_p, 65536)))
    block = int(config.block_vertices)
    if block >= chunks_n:
        block -= block % chunks_n  # whole chunks per block: each compressed chunk is written once
    comp = {"compression": "gzip", "compression_opts": GZIP_LEVEL, "shuffle": True}
    basis_ds = out.create_dataset("basis", (n_p, 2, 3), np.float32, chunks=(chunks_n, 2, 3), **comp)
    n_gauge_ds = out.create_dataset("n_gauge", (n_p,), np.int32, chunks=(chunks_n,), **comp)
    radius_ds = out.create_dataset("gauge_radius_mm", (n_p,), np.float32, chunks=(chunks_n,), **comp)
    out["time_s"] = fin["time_s"][...].astype(np.float64)
    out["iop_mmhg"] = fin["iop_mmhg"][...].astype(np.float64)
    tails = {"E": (3,), "E_sigma": (3,), "principal": (2,), "principal_sigma": (2,)}
    dsets = {name: create_compact(out, name, (n_s, n_p) + tails[name], (1, chunks_n) + tails[name])
             for name in STORED_STRAIN_FIELDS}
    support = plan.support
    cols = np.arange(len(support))
    rigid = []
    batches = _state_batches(n_s, min(block, n_p), config.chunk_mb)
    report(0.07, "strain: the support points of every state")
    store = _SupportStore(du, dsg, support, pts, weights, config, cs, batches,
                          Path(folder) if folder is not None else Path("."), rigid)
    writer = _ChunkStates(dsets)
    opts = _operator_options(finite_all, finite_any, config)
    # the smoothing-bias check: the same support fitted over half the gauge's area
    half = half_gauge_support(plan) if config.bias_check and np.ndim(radius) == 0 else None
    n_valid = n_gauge_sum = truncated = 0
    try:
        for r0 in range(0, n_p, block):
            rows = slice(r0, min(r0 + block, n_p))
            op = build_gauge_operator(pts, normals, radius, rows=rows, plan=plan, **opts)
            op = dataclasses.replace(op, variance_factor=correlation_factor(op, pts, correlation_mm))
            local_half = None
            if half is not None:
                op_half = build_gauge_operator(pts, normals, float(radius) / math.sqrt(2.0), rows=rows, plan=half,
                                               **opts)
                local_half = dataclasses.replace(op_half, support=cols,
                                                 variance_factor=correlation_factor(op_half, pts, correlation_mm))
                del op_half
            basis_ds[rows] = op.basis.astype(np.float32)
            n_gauge_ds[rows] = op.n_gauge.astype(np.int32)
            radius_ds[rows] = op.radius_mm.astype(np.float32)
            n_valid += int(op.valid.sum())
            n_gauge_sum += int(op.n_gauge[op.valid].sum())
            truncated += op.truncated
            # the operator's columns index the support points' own arrays
            local = dataclasses.replace(op, support=cols)
            for k, (s0, s1) in enumerate(batches):
                u_sup, sg_sup = store.batch(k)
                res = gauge_strain_states(local, u_sup, sg_sup, local_half, z=config.bias_z, dtype=np.float32)
                for name in dsets:
                    writer.write(name, s0, r0, res[name][:s1 - s0])
                del res
            del op, local, local_half
            report(0.1 + 0.9 * rows.stop / n_p, f"strain: {rows.stop}/{n_p} vertices, {n_s} states")
    finally:
        writer.close()
        store.close()
    if truncated:
        log.info("%d gauges held more than the queried support points (their nearest ones were used)", truncated)
    log.info("strain: %d of %d vertices with a gauge fit (gauge %.3g mm, %d support points, %.1f per gauge)",
             n_valid, n_p, config.gauge_mm, len(support), n_gauge_sum / n_valid if n_valid else 0.0)
    out.attrs["gauge_mm"] = float(config.gauge_mm)
    out.attrs["rigid_body_removed"] = int(config.remove_rigid_body)
    if rigid:
        out.attrs["rigid_body_json"] = json.dumps(sorted(rigid, key=lambda r: r["state"]))
    out.attrs["units_json"] = json.dumps(STRAIN_UNITS)
    out.attrs["config_json"] = json.dumps(_result_config(config))
    out.attrs["noise_correlation_mm"] = float(correlation_mm)
    out.attrs["bias_checked"] = int(half is not None)
    out.attrs["support_spacing_mm"] = float(min(plan.spacings))
    out.attrs["n_support"] = int(len(support))
    out.attrs["derived_on_reading"] = json.dumps(["direction_max", "area_change", "equivalent", "max_shear"])
    out.attrs["version"] = __version__
