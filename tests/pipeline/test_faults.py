"""Faults: two runs at once, kill -9 and SIGTERM mid-run, temporaries left by a crash, a full disk."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from conftest import espi3d

from espi3d.errors import StageError
from espi3d.faults import disk_full_message, remove_stale_temporaries, require_space, results_lock


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in stderr, stderr[-3000:]
    return lines[0]


def test_a_second_writer_is_refused_with_one_line_naming_the_first(tiny, tmp_path):
    results = tmp_path / "results"
    with results_lock(results, "espi3d test"):
        r = espi3d("phase", tiny, "--out", results)
    assert r.returncode == 2
    line = _one_line(r.stderr)
    assert f"pid {os.getpid()}" in line and "being written" in line
    # re-entrant in one process; released on exit
    with results_lock(results), results_lock(results):
        pass
    assert espi3d("phase", tiny, "--out", results, "-q").returncode == 0


def test_two_runs_at_once_never_crash_or_corrupt(tiny, tmp_path):
    results = tmp_path / "results"
    cmd = [sys.executable, "-m", "espi3d.cli", "phase", str(tiny), "--out", str(results), "-q"]
    a = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    time.sleep(0.2)
    b = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    outs = [(p.wait(timeout=300), p.stderr.read()) for p in (a, b)]
    assert all(rc in (0, 2) for rc, _ in outs), outs
    assert any(rc == 0 for rc, _ in outs), outs
    for rc, err in outs:
        if rc == 2:
            assert "being written" in _one_line(err)
    with h5py.File(results / "phase" / "cam1.h5") as f:
        assert f.attrs["complete"] == 1


def test_stale_temporaries_are_removed_and_resume_files_kept(tmp_path):
    r = tmp_path / "results"
    (r / "phase").mkdir(parents=True)
    stale = [r / ".displacement.h5.ab12cd34.h5", r / "phase" / ".x.h5.9f8e7d6c.part"]
    keep = [r / "phase" / ".cam1.h5.part", r / "phase" / ".cam1.resume.npz", r / "displacement.h5"]
    for p in stale + keep:
        p.write_bytes(b"x")
    (r / ".shape.k2j3h4g5").mkdir()
    with results_lock(r):
        pass
    assert not any(p.exists() for p in stale) and not (r / ".shape.k2j3h4g5").exists()
    assert all(p.exists() for p in keep)
    assert remove_stale_temporaries(r) == []


def test_not_enough_space_is_one_line_before_the_work(tmp_path, monkeypatch):
    usage = shutil.disk_usage(tmp_path)
    with pytest.raises(StageError, match=r"needs about .* GB, .* GB are free"):
        require_space(tmp_path, usage.free * 2, "a test file")
    require_space(tmp_path, 1000, "a small file")
    full = OSError(28, os.strerror(28), str(tmp_path / "x.h5"))
    assert "no space left" in disk_full_message(full) and "x.h5" in disk_full_message(full)
    assert "file too large" in disk_full_message(RuntimeError("Can't write data (File too large)"))
    assert disk_full_message(OSError(2, "No such file or directory")) is None


def _no_temporaries(results):
    import re

    pat = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.[A-Za-z0-9]+$|^\.shape\.")
    return [p for p in results.rglob(".*") if pat.match(p.name)]


def _u(results):
    with h5py.File(results / "displacement.h5") as f:
        return f["u_nm"][...]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_killed_run_resumes_to_the_same_result(tiny, tmp_path, sig):
    ref = tmp_path / "ref"
    r = espi3d("run", tiny, "--out", ref, "--shape-from", "truth", "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "espi3d.cli", "run", str(tiny), "--out", str(out), "--shape-from", "truth", "-q"]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "matching.h5").exists():  # kill it mid-chain
        time.sleep(0.05)
    p.send_signal(sig)
    rc = p.wait(timeout=120)
    err = p.stderr.read()
    if sig == signal.SIGTERM and rc != 0:
        assert rc == 143, (rc, err[-2000:])
        assert "terminated" in _one_line(err)
    r = espi3d("run", tiny, "--out", out, "--shape-from", "truth", "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    assert np.array_equal(_u(ref), _u(out), equal_nan=True)
    assert _no_temporaries(out) == []


def _fsize_limit(nbytes):
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return limit


@pytest.mark.parametrize("stage", ["match", "displacement"])
def test_a_file_size_limit_is_one_line_and_leaves_nothing(tiny, tmp_path, stage):
    """ulimit -f below a stage's output: refused before the write (HDF5 can crash when a write fails)."""
    out = tmp_path / "results"
    assert espi3d("phase", tiny, "--out", out, "-q").returncode == 0
    if stage == "displacement":
        assert espi3d("match", tiny, "--out", out, "--shape-from", "truth", "-q").returncode == 0
    limit = (out / "matching.h5").stat().st_size + 500_000 if stage == "displacement" else 3_000_000
    r = espi3d(stage, tiny, "--out", out, "--shape-from", "truth", "-q", preexec_fn=_fsize_limit(limit))
    assert r.returncode == 2, r.stderr[-2000:]
    line = _one_line(r.stderr)
    assert "file-size limit (ulimit -f)" in line, line
    assert _no_temporaries(out) == [] and not (out / "displacement.h5").exists()


def test_a_write_that_fails_half_way_is_one_line_naming_the_file(tmp_path, monkeypatch):
    """The limit met anyway (the estimate too low): the line names the file by its final name."""
    import espi3d.faults as faults

    monkeypatch.setattr(faults, "_file_size_limit", lambda: None)
    from espi3d.io import atomic_path

    target = tmp_path / "out.bin"
    code = ("import resource, sys\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))\n"
            "from pathlib import Path\nfrom espi3d.io import atomic_path\nfrom espi3d.faults import disk_full_message\n"
            f"try:\n    with atomic_path(Path({str(target)!r})) as tmp:\n        tmp.write_bytes(b'x' * 1_000_000)\n"
            "except OSError as exc:\n    print(disk_full_message(exc))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "file too large" in r.stdout and "nothing half-written was kept" in r.stdout, r.stdout
    assert not target.exists() and _no_temporaries(tmp_path) == []


def test_a_full_disk_is_one_line(tiny, tmp_path):
    """A 6 MB tmpfs (mounted in a private mount namespace): phase's maps do not fit."""
    if not shutil.which("unshare"):
        pytest.skip("no unshare: cannot mount a small file system here")
    mnt = tmp_path / "small"
    mnt.mkdir()
    script = (f'mount -t tmpfs -o size=6m tmpfs "{mnt}" || exit 97; '
              f'"{sys.executable}" -m espi3d.cli phase "{tiny}" --out "{mnt}/results" -q')
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True)
    if r.returncode == 97 or "unshare:" in r.stderr:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()[:200]}")
    assert r.returncode == 2, r.stderr[-2000:]
    line = _one_line(r.stderr)
    assert "not enough disk space" in line or "no space left" in line, line


def test_ctrl_c_is_one_line_and_keeps_finished_outputs(tiny, tmp_path):
    out = tmp_path / "results"
    cmd = [sys.executable, "-m", "espi3d.cli", "run", str(tiny), "--out", str(out), "--shape-from", "truth", "-q"]
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / ".stages" / "phase.json").exists():
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    rc = p.wait(timeout=120)
    err = p.stderr.read()
    if rc == 0:
        pytest.skip("the run finished before the signal arrived")
    assert rc == 130, (rc, err[-2000:])
    assert "interrupted" in _one_line(err)
    assert (out / "phase" / "cam1.h5").is_file()
    assert _no_temporaries(out) == []


def test_a_truncated_output_is_redone_not_trusted(tiny, tmp_path):
    out = tmp_path / "results"
    assert espi3d("run", tiny, "--out", out, "--shape-from", "truth", "-q").returncode == 0
    ref = _u(out)
    disp = out / "displacement.h5"
    with open(disp, "r+b") as f:
        f.truncate(disp.stat().st_size // 2)
    r = espi3d("run", tiny, "--out", out, "--shape-from", "truth")
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("displacement "))
    assert "truncated" in line, r.stdout
    assert np.array_equal(ref, _u(out), equal_nan=True)


def test_sigterm_during_shape_is_one_line_without_a_native_stack_dump(tiny, tmp_path):
    """pycolmap's glog installs its own SIGTERM handler at import; the CLI's replaces it."""
    out = tmp_path / "results"
    p = subprocess.Popen([sys.executable, "-m", "espi3d.cli", "shape", str(tiny), "--out", str(out), "-q"],
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while time.time() < deadline and not any(out.glob(".shape.*")):  # inside the stage's work
        time.sleep(0.05)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    rc = p.wait(timeout=120)
    err = p.stderr.read()
    if rc == 0:
        pytest.skip("the shape stage finished before the signal arrived")
    assert rc == 143, (rc, err[-2000:])
    assert "terminated" in _one_line(err)
    assert _no_temporaries(out) == []


@pytest.mark.slow
def test_shape_killed_then_rerun_gives_the_same_bytes(tiny, tmp_path):
    """The shape stage is repeatable (one COLMAP thread by default): a kill -9 and a rerun give the
    same cameras, cloud and mesh as an uninterrupted run."""
    ref = tmp_path / "ref"
    r = espi3d("shape", tiny, "--out", ref, "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, "-m", "espi3d.cli", "shape", str(tiny), "--out", str(out), "-q"],
                         stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not any(out.glob(".shape.*")):
        time.sleep(0.05)
    time.sleep(3.0)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=60)
    r = espi3d("shape", tiny, "--out", out, "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("cameras.json", "shape/mesh.ply", "shape/points.ply"):
        assert (ref / f).read_bytes() == (out / f).read_bytes(), f
    assert _no_temporaries(out) == []
