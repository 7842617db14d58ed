"""The CLI itself: ``espi3d check`` (and ``evaluate --out FILE``) on every bad experiment prints the
catalogued line on stderr and nothing else, at the level of file descriptors (where libpng, libjpeg
and HDF5 write), and exits with the catalogued status."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from bad_input_cases import CASES, catalogue, line_pattern
from test_experiment_loader import make_experiment

ESPI3D = [sys.executable, "-m", "espi3d.cli"]

# Runs espi3d.cli.main on each command line in one process (one start-up instead of forty),
# with fds 1 and 2 sent to files per command.
DRIVER = """
import json, os, sys, tempfile
from espi3d.cli import main
res = {}
for case, argv in json.loads(sys.argv[1]).items():
    with tempfile.TemporaryFile("w+") as so, tempfile.TemporaryFile("w+") as se:
        saved = os.dup(1), os.dup(2)
        os.dup2(so.fileno(), 1)
        os.dup2(se.fileno(), 2)
        try:
            rc = main(argv)
        except BaseException as exc:
            rc = repr(exc)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
        so.seek(0)
        se.seek(0)
        res[case] = [rc, so.read(), se.read()]
print(json.dumps(res))
"""


def test_cli_prints_one_line_and_exits_2(tmp_path):
    base = make_experiment(tmp_path / "base")
    commands, names = {}, {}
    for case in CASES:
        root = tmp_path / case
        shutil.copytree(base, root, symlinks=True)
        CASES[case](root)
        commands[case] = ["check", str(root)]
        names[case] = {"EXP": str(root.resolve())}
    out = tmp_path / "results.txt"
    out.write_text("")
    commands["out-is-file"] = ["evaluate", str(base), "--out", str(out)]
    names["out-is-file"] = {"OUT": str(out)}
    # the real entry point, once, beside the driver: a bad experiment and the undamaged one
    real = subprocess.Popen([*ESPI3D, "check", str(tmp_path / "h5-frames-group")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    control = subprocess.Popen([*ESPI3D, "check", str(base)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    driver = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(commands)], capture_output=True, text=True,
                            timeout=300)
    assert driver.returncode == 0 and driver.stderr == "", driver.stderr
    rows = catalogue()
    for case, (rc, stdout, stderr) in json.loads(driver.stdout).items():
        assert rc == int(rows[case]["exit"]), (case, rc, stderr)
        assert stdout == "", (case, stdout)
        assert stderr.count("\n") == 1 and stderr.endswith("\n"), (case, stderr)
        assert line_pattern(rows[case]["line"], **names[case]).fullmatch(stderr.rstrip("\n")), (case, stderr)
    stdout, stderr = real.communicate(timeout=120)
    assert real.returncode == 2 and stdout == ""
    assert line_pattern(rows["h5-frames-group"]["line"], **names["h5-frames-group"]).fullmatch(stderr.rstrip("\n"))
    stdout, stderr = control.communicate(timeout=120)
    assert control.returncode == 0 and stderr == "" and "camera cam3" in stdout
    assert Path(tmp_path / "base" / "results").exists() is False  # check writes nothing
