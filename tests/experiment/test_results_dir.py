"""The results folder: a regular file in its place or a read-only experiment is one line before any work."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from bad_input_cases import catalogue, line_pattern
from espi3d.errors import Espi3dError
from espi3d.experiment import load_experiment
from espi3d.io import ensure_results_dir
from test_experiment_loader import make_experiment


def _matches(case, error, **names):
    row = catalogue()[case]
    assert row["exit"] == "2"
    assert line_pattern(row["line"], **names).fullmatch(f"error: {error}"), str(error)


def test_out_is_a_file(tmp_path):
    root = make_experiment(tmp_path / "exp")
    out = tmp_path / "results.txt"
    out.write_text("")
    with pytest.raises(Espi3dError) as info:
        load_experiment(root, results_dir=out)
    _matches("out-is-file", info.value, OUT=str(out))


def test_results_dir_is_a_file(tmp_path):
    out = tmp_path / "res"
    out.write_text("")
    with pytest.raises(Espi3dError) as info:
        ensure_results_dir(out)
    _matches("results-dir-is-file", info.value, OUT=str(out))
    assert ensure_results_dir(tmp_path / "a" / "b").is_dir()  # the control: made, parents too


def _read_only_command(root, code):
    """Run ``code`` with ``root`` read-only: a private read-only bind mount as root, chmod otherwise."""
    py = [sys.executable, "-c", code]
    if os.geteuid() != 0:
        os.chmod(root, 0o555)
        return subprocess.run(py, capture_output=True, text=True)
    if not shutil.which("unshare"):
        pytest.skip("root without unshare: no way to make a folder read-only for root")
    script = f'mount --bind -o ro "{root}" "{root}" && exec "$@"'
    res = subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", *py], capture_output=True, text=True)
    if "mount:" in res.stderr or "unshare:" in res.stderr:
        pytest.skip(f"cannot make a read-only mount here: {res.stderr.strip()}")
    return res


def test_read_only_experiment(tmp_path):
    root = make_experiment(tmp_path / "exp")
    code = (
        "import sys\nfrom espi3d.errors import Espi3dError\nfrom espi3d.io import ensure_results_dir\n"
        f"try:\n    ensure_results_dir({str(root / 'results')!r})\n"
        "except Espi3dError as e:\n    print(e)\n    sys.exit(2)\n"
    )
    try:
        res = _read_only_command(root, code)
    finally:
        os.chmod(root, 0o755)
    assert res.returncode == 2, res.stderr
    _matches("results-read-only", res.stdout.strip(), EXP=str(root))
    assert not (root / "results").exists()


def test_convert_on_read_only_experiment(tmp_path):
    """``espi3d convert`` writes into the experiment: read-only is one line, and nothing is left."""
    root = make_experiment(tmp_path / "exp")
    code = f"import sys\nfrom espi3d.cli import main\nsys.exit(main(['convert', '-q', {str(root)!r}]))\n"
    try:
        res = _read_only_command(root, code)
    finally:
        os.chmod(root, 0o755)
    assert res.returncode == 2 and res.stdout == "", res.stderr
    assert res.stderr.count("\n") == 1, res.stderr
    _matches("convert-read-only", res.stderr.strip().removeprefix("error: "), EXP=str(root))
    assert sorted(p.name for p in (root / "espi").iterdir()) == ["cam1", "cam2", "cam3"]
