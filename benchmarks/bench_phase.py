"""Throughput of the phase stage on a full-size four-camera test, against plain NumPy.

The benchmark writes its own experiment-format stacks (``espi/<camera>.h5``, dataset ``frames``
(S, 4, 1024, 1280) uint8, uncompressed) of synthetic speckle frames to a scratch folder (kept
between runs, ``--tmp``), then times :func:`espi3d.phase.phase_camera` reading them and writing
``<camera>.h5`` (retrieval, reference differencing, filtering, noise estimate, temporal
unwrapping, storage of the maps: ``--format``, int16 fixed point by default, float32 phase + mask
timed too), with the cameras shared by ``--workers`` processes.
The timed configuration is the stage's real-time one, ``PhaseConfig(spin=False,
window_choice=0)`` (the 7 px box in one fused pass); ``--spin`` times the default, offline one
(the oriented window along the fringes, several times slower), ``--window-choice 0.5`` the
fused box with the window choice (whose cost here covers the whole frame: these frames are
speckle everywhere, where the rig's specimen fills an eighth of it).

Definitions (printed with ``--json``):

- ``maps_per_s``: phase maps written per second over all cameras (wall clock of the timed run;
  the worker processes are started and warmed before the clock starts, ``startup_s``).
- ``realtime_factor``: ``maps_per_s`` over the rate at which the paper's rig makes maps, i.e.
  4 cameras x 90 frames/s / 4 frames per map = 90 maps/s in classic mode and 4 x 90 = 360
  maps/s in sliding mode (one map per frame). 1 = keeps up with the cameras.
- ``frames_mpx_per_s``: camera frames consumed per second, in megapixels.
- ``peak_rss_mb``: the largest peak resident memory of a worker process; ``peak_rss_mb_short``
  is that of a run over a quarter of the states (memory must not grow with the test).
- ``cpu_s``, ``cpu_share``, ``maps_per_cpu_s``, ``realtime_factor_idle_estimate``: the CPU time
  the workers got (on a machine shared with other users the wall clock also counts their
  processes); maps per CPU-second times the workers estimates the idle-machine rate.
- ``write_wait_s`` (per camera), ``direct_io``: how long the computation waited for its maps to
  be written, and whether they went by direct I/O (:mod:`espi3d.phase.mapstore`; the file
  system of ``--tmp`` decides).
- ``<mode>`` (``classic``, ``sliding``): maps stored in ``--format``; ``<mode>_dropped``: the
  same run with the maps dropped (the computation alone, against which the storage's cost
  reads; ``--no-storage`` times only this, under ``<mode>``); ``<mode>_float32``: stored as
  float32 phase + uint8 mask.
- ``storage_efficiency`` (per mode): the stored rate over the lower of the computation's rate and
  the disk's cap for the format (1 = storage costs nothing beyond what the disk itself limits).
- ``compute_speedup_against`` (per mode, with ``--against REV``): the computation's rate (maps
  dropped) over that of revision REV, checked out into a temporary worktree and timed in the
  same run (``<mode>_dropped_against``). With ``--repeat K`` both are timed K times,
  alternating, and the runs of median rate are compared; ``compute_speedup_against_runs`` has
  each pair's ratio and ``compute_speedup_against_cpu`` the ratio of maps per CPU-second (on a
  machine shared with other users, the figure their load disturbs least).
- ``classic_buffered``, ``direct_vs_buffered``: the classic run again with the maps written
  through the page cache (plain ``pwrite``), and the classic rate over it.
- ``disk_direct_write_gb_per_s``, ``storage_cap_realtime_factor``: the sustained direct-I/O write
  speed of ``--tmp``'s file system (4 GB written), and the real-time factors it alone allows at
  6.5 MB per map (``*_float32``: phase and mask), at 5.2 MB (``*_phase_only``: the float32 phase
  alone) and at 2.6 MB (``*_int16``).
- ``memory_write``: write speed of fresh and of touched memory on this machine
  (:func:`memory_probe`), to read the figures above against.
- ``speedup_vs_numpy``: single-process maps/s of the stage over a straightforward NumPy
  implementation of the same steps (NumPy arithmetic, ``np.arctan2``, ``cv2.boxFilter`` for the
  window sums, ``h5py`` I/O), measured on the same camera in the same run.

Run: ``python benchmarks/bench_phase.py --json`` (add ``--states 200`` for longer runs;
``--touch-memory-gb 10`` on a VM whose fresh memory is slow to first touch, ``memory_write``;
``--no-storage`` drops the maps instead of writing them, for the computation's own rate;
``--cold`` drops the frame stacks from the page cache first, so that the frames come from the
disk, ``cold_frames``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import h5py  # noqa: E402
import numpy as np  # noqa: E402

H, W, N = 1024, 1280, 4
STEP = -math.pi / 2
RIG_FRAME_RATE = 90.0
RIG_CAMERAS = 4


def rig_maps_per_s(mode: str) -> float:
    """Maps per second the paper's rig makes: 90 classic (a map per 4 frames), 360 sliding."""
    return RIG_CAMERAS * RIG_FRAME_RATE / (N if mode == "classic" else 1)


def _generate(path: Path, states: int, seed: int) -> None:
    """Speckle frames of a growing bump (about 2 fringes per 10 states) with camera noise."""
    from espi3d.phase.synthetic import speckle_field

    rng = np.random.default_rng(seed)
    field = speckle_field((H, W), 2.5, rng)
    io = 25.0 * np.abs(field) ** 2
    a = (40.0 + io).astype(np.float32)
    b = (2 * np.sqrt(40.0 * io)).astype(np.float32)
    theta = np.angle(field).astype(np.float32)
    yy, xx = np.mgrid[:H, :W].astype(np.float32)
    bump = np.exp(-((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (2 * 300.0**2)).astype(np.float32)
    noise = [rng.standard_normal((H, W), dtype=np.float32) * 2.0 for _ in range(7)]
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as f:
        d = f.create_dataset("frames", (states, N, H, W), np.uint8)  # contiguous, uncompressed
        buf = np.empty((N, H, W), np.uint8)
        for s in range(states):
            ph = theta + np.float32(1.2 * s) * bump
            for h in range(N):
                i = a + b * np.cos(ph + np.float32(h * STEP)) + noise[(s * N + h) % 7]
                np.clip(np.rint(i), 0, 255, out=i)
                buf[h] = i
            d[s] = buf
    os.replace(tmp, path)


def make_stacks(root: Path, cameras: int, states: int) -> list[Path]:
    root.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(cameras):
        p = root / f"cam{k + 1}.h5"
        ok = False
        if p.exists():
            with h5py.File(p, "r") as f:
                ok = f["frames"].shape == (states, N, H, W)
        if not ok:
            _generate(p, states, seed=k)
        paths.append(p)
    return paths


def _stack(path, states=None):
    """The experiment loader's own frame stack over ``espi/<camera>.h5`` (what ``run_phase`` reads)."""
    from espi3d.experiment import FrameStack

    with h5py.File(path, "r") as f:
        shape, dtype = f["frames"].shape, f["frames"].dtype
    if states is not None:
        shape = (states,) + tuple(shape[1:])
    return FrameStack(Path(path).stem, "h5", shape, dtype, path=Path(path))


def _worker_init():
    # Warm the imports and load the JIT cache (a tiny run of each mode) before the clock starts.
    import tempfile

    if os.environ.get("ESPI3D_BENCH_SRC"):  # --against: that revision's code (nothing of espi3d is imported yet)
        sys.path.insert(0, os.environ["ESPI3D_BENCH_SRC"])

    from espi3d.phase import phase_camera
    from espi3d.phase.synthetic import SpeckleSimulator

    cv2.setNumThreads(1)
    sim = SpeckleSimulator((48, 64), seed=0)
    frames = sim.stack(np.zeros((3, 48, 64), np.float32))
    with tempfile.TemporaryDirectory() as d:
        # From an HDF5 stack as the timed runs read theirs: the stage maps such frames read-only,
        # a type of its own for the kernels, which would otherwise be compiled inside the timed
        # run wherever the JIT cache is cold (always for --against's fresh worktree).
        src = Path(d) / "warm_frames.h5"
        with h5py.File(src, "w") as f:
            f.create_dataset("frames", data=np.asarray(frames))  # contiguous, uncompressed
        for mode in ("classic", "sliding"):
            phase_camera(frames, Path(d) / f"{mode}.h5", _config(mode), camera="warm", phase_step_rad=STEP)
            st = _stack(src)
            try:
                phase_camera(st, Path(d) / f"{mode}_h5.h5", _config(mode), camera="warm", phase_step_rad=STEP)
            finally:
                st.close()


def _warm(_):
    return os.getpid()


def _config(mode):
    """The timed configuration: the stage's real-time one, the fused 7 px box alone
    (``PhaseConfig(spin=False, window_choice=0)``), unless ``--spin`` (the default, offline
    configuration) or ``--window-choice`` ask for another."""
    from espi3d.phase import PhaseConfig

    import dataclasses

    kw = {"mode": mode, "spin": os.environ.get("ESPI3D_BENCH_SPIN") == "1"}
    kw["window_choice"] = float(os.environ.get("ESPI3D_BENCH_WINDOW_CHOICE", "0"))
    if "map_format" in {f.name for f in dataclasses.fields(PhaseConfig)}:  # not in older revisions (--against)
        kw["map_format"] = os.environ.get("ESPI3D_BENCH_MAP_FORMAT", "int16")
    return PhaseConfig(**kw)


def _run_camera(args):
    src, out, mode, states, io = args
    from espi3d.phase import mapstore, phase_camera

    cv2.setNumThreads(1)
    writers = []
    init = mapstore.MapWriter.__init__

    def watched_init(self, *a, **k):  # the stage's writer, to read its wait_s and direct afterwards
        if io == "buffered":
            k["direct"] = False
        init(self, *a, **k)
        writers.append(self)

    mapstore.MapWriter.__init__ = watched_init
    write = mapstore.MapWriter._write
    if io == "none":
        mapstore.MapWriter._write = lambda self, fd, data, offset: None  # the maps are dropped
    t0 = time.perf_counter()
    c0 = _cpu()
    st = _stack(src, states)
    try:
        phase_camera(st, out, _config(mode), camera=Path(src).stem, phase_step_rad=STEP)
    finally:
        st.close()
        mapstore.MapWriter.__init__ = init
        mapstore.MapWriter._write = write
    dt = time.perf_counter() - t0
    cpu = _cpu() - c0
    with h5py.File(out, "r") as f:
        maps = f["phase_q" if "phase_q" in f else "phase_rad"].shape[0]
    io = {"write_wait_s": sum(w.wait_s for w in writers), "direct_io": all(w.direct for w in writers)}
    return maps, dt, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, cpu, io


def memory_probe(mb: int = 256) -> dict:
    """Write speed of fresh and of already-touched memory, GB/s (a figure of the machine, not
    of the stage). On a virtual machine whose host reclaims the guest's free memory, the first
    write to each page costs far more than later ones (0.33 against 9.5 GB/s measured on the
    development VM): every new page-cache page of an output file pays it, which is why the stage
    writes its maps by direct I/O (``classic_buffered`` times the page-cache way)."""
    a = np.empty(mb << 20, np.uint8)
    t = time.perf_counter()
    a[:] = 1
    t1 = time.perf_counter() - t
    t = time.perf_counter()
    a[:] = 2
    t2 = time.perf_counter() - t
    gb = mb / 1024
    return {"first_touch_gb_per_s": round(gb / t1, 2), "touched_gb_per_s": round(gb / t2, 2)}


def disk_probe(folder: Path, mb: int = 4096, block_mb: int = 5) -> float | None:
    """Sustained direct-I/O write speed of the file system of ``folder``, GB/s (None where there
    is no ``O_DIRECT``): the ceiling of the stage's storage of maps there.

    ``mb`` is large on purpose: on the development VM the first 0.5 GB went at 2.1 GB/s and
    4 GB at 1.74-1.9 GB/s (a write cache in front of the disk), and a test writes far more.
    """
    import mmap

    if not hasattr(os, "O_DIRECT"):
        return None
    block = block_mb << 20
    buf = mmap.mmap(-1, block)
    buf.write(b"\x01" * block)
    path = folder / "disk_probe.bin"
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_DIRECT)
    except OSError:
        return None
    try:
        t = time.perf_counter()
        n = max(mb // block_mb, 1)
        for k in range(n):
            os.pwrite(fd, buf, k * block)
        dt = time.perf_counter() - t
    except OSError:
        return None
    finally:
        os.close(fd)
        path.unlink(missing_ok=True)
    return round(n * block / dt / 1e9, 2)


def _cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _evict(paths) -> bool:
    """Drop the files' pages from the page cache (their next read comes from the disk)."""
    if not hasattr(os, "posix_fadvise"):
        return False
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
    return True


def run_stage(stacks, out_dir: Path, mode: str, workers: int, states=None, io="direct", cold=False,
              map_format="int16", src=None):
    import multiprocessing as mp

    # read by the spawned workers (_config, _worker_init)
    os.environ["ESPI3D_BENCH_MAP_FORMAT"] = map_format
    if src:
        os.environ["ESPI3D_BENCH_SRC"] = str(src)
    else:
        os.environ.pop("ESPI3D_BENCH_SRC", None)
    shutil.rmtree(out_dir, ignore_errors=True)
    out_dir.mkdir(parents=True)
    t_start = time.perf_counter()
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
        list(pool.map(_warm, range(workers)))
        startup = time.perf_counter() - t_start
        if cold:
            _evict(stacks)
        t0 = time.perf_counter()
        res = list(pool.map(_run_camera, [(str(s), str(out_dir / s.name), mode, states, io) for s in stacks]))
        wall = time.perf_counter() - t0
    maps = sum(r[0] for r in res)
    return {"maps": maps, "wall_s": wall, "startup_s": startup, "peak_rss_mb": max(r[2] for r in res),
            "per_camera_s": [round(r[1], 3) for r in res], "cpu_s": sum(r[3] for r in res),
            "write_wait_s": [round(r[4]["write_wait_s"], 3) for r in res],
            "direct_io": all(r[4]["direct_io"] for r in res)}


# --------------------------------------------------------------------------- NumPy baseline


def numpy_baseline(src: Path, out: Path, states: int, window: int | None = None) -> float:
    """The same steps in plain NumPy (+ cv2.boxFilter): returns maps per second."""
    if window is None:
        from espi3d.phase import PhaseConfig

        window = PhaseConfig().window  # the stage's own default, so both do the same work
    k = (window, window)
    t0 = time.perf_counter()
    with h5py.File(src, "r") as fin, h5py.File(out, "w") as fout:
        d = fin["frames"]
        ph_out = fout.create_dataset("phase_rad", (states, H, W), np.float32, chunks=(1, H, W))
        m_out = fout.create_dataset("mask", (states, H, W), np.uint8, chunks=(1, H, W))
        ref = d[0].astype(np.float32)
        xr = (ref[0] - ref[2]) / 2
        yr = (ref[1] - ref[3]) / 2
        a = ref.mean(axis=0)
        ok = (ref.max(axis=0) < 255) & (a >= 2) & (np.hypot(xr, yr) >= 0.05 * a)
        support = cv2.blur(ok.astype(np.float32), k, borderType=cv2.BORDER_CONSTANT) >= 0.5
        prev = np.zeros((H, W), np.float32)
        acc = np.zeros((H, W), np.float32)
        noise = []
        for s in range(states):
            f = d[s].astype(np.float32)
            x = (f[0] - f[2]) / 2
            y = (f[1] - f[3]) / 2
            re = x * xr + y * yr
            im = y * xr - x * yr
            good = ok & (f.max(axis=0) < 255) & (f.mean(axis=0) >= 2)
            mag = np.hypot(re, im)
            sc = np.where(good, np.sqrt(np.sqrt(mag)) / np.maximum(mag, 1e-30), 0).astype(np.float32)
            re *= sc
            im *= sc
            fr = cv2.boxFilter(re, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
            fi = cv2.boxFilter(im, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
            dphi = np.arctan2(fi, fr)
            valid = support & (fr * fr + fi * fi > 0)
            inc = dphi - prev
            inc -= 2 * np.pi * np.round(inc / (2 * np.pi))
            acc = np.where(valid, acc + inc, acc)
            prev = np.where(valid, dphi, prev)
            ph_out[s] = np.where(valid, acc, np.nan)
            m_out[s] = valid
            br = cv2.boxFilter(re, -1, (window + 2,) * 2, normalize=False, borderType=cv2.BORDER_CONSTANT)
            bi = cv2.boxFilter(im, -1, (window + 2,) * 2, normalize=False, borderType=cv2.BORDER_CONSTANT)
            sl = np.s_[::4, ::4]
            v = valid[sl]
            dd = np.arctan2(fi[sl] * br[sl] - fr[sl] * bi[sl], fr[sl] * br[sl] + fi[sl] * bi[sl])[v]
            noise.append(np.sqrt(np.mean(dd**2) / (1 - window**2 / (window + 2) ** 2)))
        fout["noise_rad"] = np.array(noise, np.float32)
    return states / (time.perf_counter() - t0)


def _single(args):
    src, out, states = args
    cv2.setNumThreads(1)
    maps, dt, rss, cpu, _ = _run_camera((src, out, "classic", states, "direct"))  # stores, as the baseline does
    return maps / dt, rss, maps / cpu


def _numpy_single(args):
    src, out, states = args
    cv2.setNumThreads(1)
    c0 = _cpu()
    rate = numpy_baseline(Path(src), Path(out), states)
    return rate, states / (_cpu() - c0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=120, help="states per camera (default 120)")
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2, one per core)")
    ap.add_argument("--mode", choices=("classic", "sliding", "both"), default="both")
    ap.add_argument("--baseline-states", type=int, default=24, help="states of the NumPy baseline run")
    ap.add_argument("--sliding-states", type=int, default=60,
                    help="states of the sliding-mode run (default 60: 4 maps per state, 6.2 GB of maps at "
                         "full size; shorter runs are dominated by each camera's set-up)")
    ap.add_argument("--tmp", type=Path, default=Path("/tmp/espi3d_bench_phase"))
    ap.add_argument("--window-choice", type=float, default=None,
                    help="PhaseConfig.window_choice of the timed runs (default 0: the real-time configuration)")
    ap.add_argument("--touch-memory-gb", type=float, default=0.0,
                    help="write this many GB of fresh memory (then free it) before the timed runs, so that a VM's "
                         "host backs the pages the outputs' page cache will take (see memory_probe); default 0")
    ap.add_argument("--spin", action="store_true",
                    help="time the stage's default offline configuration (spin filter) instead of the real-time one")
    ap.add_argument("--no-storage", action="store_true",
                    help="drop the maps instead of writing them (the computation's own rate: what storage costs)")
    ap.add_argument("--cold", action="store_true",
                    help="drop the frame stacks from the page cache before each timed run: the frames come from the disk")
    ap.add_argument("--format", choices=("int16", "float32"), default="int16",
                    help="map format of the stored runs (default int16; the float32 format is timed too, "
                         "'<mode>_float32')")
    ap.add_argument("--against", metavar="REV",
                    help="also time the computation (maps dropped) of this git revision, checked out into a "
                         "temporary worktree, in the same run: compute_speedup_against per mode")
    ap.add_argument("--repeat", type=int, default=1,
                    help="with --against: time the computation of both revisions this many times each, alternating "
                         "(their median runs are reported, compute_speedup_against_runs gives each pair's ratio)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.spin:
        os.environ["ESPI3D_BENCH_SPIN"] = "1"
    if args.window_choice is not None:
        os.environ["ESPI3D_BENCH_WINDOW_CHOICE"] = str(args.window_choice)  # the spawned workers see it

    if args.touch_memory_gb > 0:
        # in a process of its own: the peak RSS a worker reports starts from its parent's
        import subprocess

        code = ("import numpy as np\nb = []\nfor _ in range(%d):\n    a = np.empty(1 << 30, np.uint8)\n"
                "    a[::4096] = 1\n    b.append(a)\n" % int(math.ceil(args.touch_memory_gb)))
        subprocess.run([sys.executable, "-c", code], check=True)
    t = time.perf_counter()
    stacks = make_stacks(args.tmp / "espi", args.cameras, args.states)
    gen_s = time.perf_counter() - t
    # Read the stacks once so that every timed run reads from the page cache alike.
    for p in stacks:
        with open(p, "rb") as fh:
            while fh.read(1 << 24):
                pass

    import multiprocessing as mp

    result = {
        "benchmark": "bench_phase",
        "frame_shape": [H, W],
        "cameras": args.cameras,
        "states": args.states,
        "workers": args.workers,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "load_avg_before": os.getloadavg(),
        "memory_write": memory_probe(),
        "touched_memory_gb": args.touch_memory_gb,
        "generate_s": round(gen_s, 2),
        "spin": _config("classic").spin,
        "window_choice": _config("classic").window_choice,
        "storage": not args.no_storage,
        "map_format": args.format,
        "cold_frames": bool(args.cold and hasattr(os, "posix_fadvise")),
    }
    modes = ("classic", "sliding") if args.mode == "both" else (args.mode,)
    worktree = None
    if args.against:
        import subprocess
        import tempfile

        worktree = Path(tempfile.mkdtemp(prefix="espi3d_against_")) / "src_tree"
        repo = Path(__file__).resolve().parents[1]
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", "-q", str(worktree), args.against],
                       check=True)
        result["against"] = subprocess.run(["git", "-C", str(worktree), "rev-parse", "HEAD"], check=True,
                                           capture_output=True, text=True).stdout.strip()
    # (key, mode, io, map format, source tree): the stored runs in the chosen format, the
    # computation alone (maps dropped), the float32 format stored, the page-cache run
    runs = []
    for m in modes:
        if not args.no_storage:
            runs.append((m, m, "direct", args.format, None))
        dropped = (m + "_dropped" if not args.no_storage else m, m, "none", args.format, None)
        if worktree is None:
            runs.append(dropped)
        if not args.no_storage and args.format != "float32":
            runs.append((m + "_float32", m, "direct", "float32", None))
        if worktree is not None:
            # the two computations alternate, --repeat times each: what the machine's other
            # users do meanwhile falls on both alike
            for _ in range(max(args.repeat, 1)):
                runs += [dropped, (m + "_dropped_against", m, "none", args.format, worktree / "src")]
    if not args.no_storage and "classic" in modes:
        # the same run through the page cache (plain writes), for the direct I/O's ratio
        runs.append(("classic_buffered", "classic", "buffered", "float32", None))
    timed = {}
    for key, mode, run_io, fmt, src in runs:
        n_states = args.states if mode == "classic" else min(args.sliding_states, args.states)
        r = run_stage(stacks, args.tmp / f"out_{key}", mode, args.workers, states=n_states, io=run_io,
                      cold=args.cold, map_format=fmt, src=src)
        maps_per_s = r["maps"] / r["wall_s"]
        rig_rate = rig_maps_per_s(mode)
        frames = args.cameras * n_states * N
        timed.setdefault(key, []).append({
            "states": n_states,
            "maps": r["maps"],
            "wall_s": round(r["wall_s"], 3),
            "startup_s": round(r["startup_s"], 3),
            "maps_per_s": round(maps_per_s, 2),
            "realtime_factor": round(maps_per_s / rig_rate, 3),
            "rig_maps_per_s": rig_rate,
            "frames_mpx_per_s": round(frames * H * W / 1e6 / r["wall_s"], 1),
            # CPU time the workers got: on a shared machine the wall clock also counts the
            # other users' processes; maps per CPU-second x workers is the idle-machine rate
            # (if nothing else, e.g. memory bandwidth, saturates first).
            "cpu_s": round(r["cpu_s"], 3),
            "cpu_share": round(r["cpu_s"] / (r["wall_s"] * args.workers), 3),
            "maps_per_cpu_s": round(r["maps"] / r["cpu_s"], 2),
            "realtime_factor_idle_estimate": round(r["maps"] / r["cpu_s"] * args.workers / rig_rate, 3),
            "peak_rss_mb": round(r["peak_rss_mb"], 1),
            "per_camera_s": r["per_camera_s"],
            # time each camera's computation waited for its maps to be written (the storage's
            # share of the wall clock), and whether they went by direct I/O (espi3d.phase.mapstore)
            "write_wait_s": r["write_wait_s"],
            "direct_io": r["direct_io"],
            "map_format": fmt if run_io != "none" else None,
        })
        shutil.rmtree(args.tmp / f"out_{key}", ignore_errors=True)
    for key, entries in timed.items():
        # a repeated run: the one of median rate, with every run's rate
        entry = sorted(entries, key=lambda e: e["maps_per_s"])[(len(entries) - 1) // 2]
        if len(entries) > 1:
            entry = dict(entry, maps_per_s_runs=[e["maps_per_s"] for e in entries],
                         maps_per_cpu_s_runs=[e["maps_per_cpu_s"] for e in entries])
        result[key] = entry
    if worktree is not None:
        import subprocess

        subprocess.run(["git", "-C", str(worktree), "worktree", "remove", "--force", str(worktree)], check=False)
        shutil.rmtree(worktree.parent, ignore_errors=True)
        ours = {m: timed[m + ("_dropped" if not args.no_storage else "")] for m in modes}
        theirs = {m: timed[m + "_dropped_against"] for m in modes}
        result["compute_speedup_against"] = {
            m: round(result[m + ("_dropped" if not args.no_storage else "")]["maps_per_s"]
                     / result[m + "_dropped_against"]["maps_per_s"], 3) for m in modes}
        # each alternating pair's ratio, and the ratio of the CPU time per map (medians): on a
        # shared machine the latter does not count the time the others' processes took
        result["compute_speedup_against_runs"] = {
            m: [round(a["maps_per_s"] / b["maps_per_s"], 3) for a, b in zip(ours[m], theirs[m])] for m in modes}
        result["compute_speedup_against_cpu"] = {
            m: round(float(np.median([e["maps_per_cpu_s"] for e in ours[m]]))
                     / float(np.median([e["maps_per_cpu_s"] for e in theirs[m]])), 3) for m in modes}
    os.environ["ESPI3D_BENCH_MAP_FORMAT"] = args.format
    os.environ.pop("ESPI3D_BENCH_SRC", None)
    # after the timed runs: writing 4 GB leaves a VM's host flushing for a while (a classic run
    # right after it once ran at a quarter of its speed)
    disk = result["disk_direct_write_gb_per_s"] = disk_probe(args.tmp)
    if disk:
        # what the disk alone allows, at 6.5 MB of phase + mask per map (4 + 1 bytes per pixel),
        # with the float32 phase alone (4 bytes per pixel: no mask, nothing else written), and
        # in the int16 format (2 bytes per pixel, no mask dataset)
        caps = {}
        for key, per_px in (("_float32", 5), ("_phase_only", 4), ("_int16", 2)):
            cap = disk * 1e9 / (H * W * per_px)
            for mode in ("classic", "sliding"):
                caps[mode + key] = round(cap / rig_maps_per_s(mode), 2)
        result["storage_cap_realtime_factor"] = caps
        if not args.no_storage:
            # stored over the lower of what the computation (maps dropped) and the disk allow:
            # 1 = storage costs nothing beyond the disk's own limit
            result["storage_efficiency"] = {
                m: round(result[m]["realtime_factor"] / min(result[m + "_dropped"]["realtime_factor"],
                                                           caps[f"{m}_{args.format}"]), 3) for m in modes}
    if "classic_buffered" in result:
        result["direct_vs_buffered"] = round(result["classic"]["maps_per_s"] / result["classic_buffered"]["maps_per_s"], 2)

    # Single-process comparison with NumPy on camera 1, and memory at a quarter of the states.
    ctx = mp.get_context("spawn")
    single_dir = args.tmp / "out_single"
    shutil.rmtree(single_dir, ignore_errors=True)
    single_dir.mkdir(parents=True)
    bs = min(args.baseline_states, args.states)
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_worker_init) as pool:
        list(pool.map(_warm, [0]))
        ours, _, ours_cpu = pool.submit(_single, (str(stacks[0]), str(single_dir / "ours.h5"), bs)).result()
        base, base_cpu = pool.submit(_numpy_single, (str(stacks[0]), str(single_dir / "numpy.h5"), bs)).result()
    with ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_worker_init) as pool:
        _, rss_short, _ = pool.submit(_single, (str(stacks[0]), str(single_dir / "short.h5"), max(args.states // 4, 2))).result()
    shutil.rmtree(single_dir, ignore_errors=True)
    result["single_process"] = {
        "states": bs,
        "maps_per_s": round(ours, 2),
        "numpy_maps_per_s": round(base, 2),
        "speedup_vs_numpy": round(ours / base, 2),
        "maps_per_cpu_s": round(ours_cpu, 2),
        "numpy_maps_per_cpu_s": round(base_cpu, 2),
        "speedup_vs_numpy_cpu": round(ours_cpu / base_cpu, 2),
    }
    c = result.get("classic") or result[modes[0]]
    result["maps_per_s"] = c["maps_per_s"]
    result["realtime_factor"] = c["realtime_factor"]
    result["frames_mpx_per_s"] = c["frames_mpx_per_s"]
    result["peak_rss_mb"] = max(result[m]["peak_rss_mb"] for m in modes)
    result["peak_rss_mb_short"] = round(rss_short, 1)
    result["speedup_vs_numpy"] = result["single_process"]["speedup_vs_numpy"]
    result["realtime_factor_idle_estimate"] = c["realtime_factor_idle_estimate"]
    if "sliding" in result:
        result["realtime_factor_sliding"] = result["sliding"]["realtime_factor"]
        result["realtime_factor_sliding_idle_estimate"] = result["sliding"]["realtime_factor_idle_estimate"]
    result["load_avg_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
