"""``espi3d run`` keeps work done by hand, reruns only what an option change touches, reads run.toml."""

from __future__ import annotations

import json
import shutil
import tomllib

import pytest
from conftest import espi3d

from espi3d.options import ConfigError
from espi3d.pipeline import RunConfig, load_run_config


def _espi3d(*args):
    return espi3d(*args)


def _stages(stdout: str) -> dict[str, str]:
    out = {}
    for line in stdout.splitlines():
        parts = line.split(None, 1)
        if len(parts) == 2 and parts[0] in ("phase", "shape", "matching", "displacement", "strain", "export", "report"):
            out[parts[0]] = parts[1]
    return out


def test_run_keeps_a_phase_made_by_hand_then_reruns_only_what_an_option_changes(tiny, tmp_path):
    exp = tmp_path / "exp"
    shutil.copytree(tiny, exp)
    r = _espi3d("phase", str(exp), "--no-spin", "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    phase_file = exp / "results" / "phase" / "cam1.h5"
    made = phase_file.stat().st_mtime_ns

    r = _espi3d("run", str(exp), "--shape-from", "truth")
    assert r.returncode == 0, r.stderr[-2000:]
    st = _stages(r.stdout)
    # (run also stores the maps as int16, another option `espi3d phase` alone was not given)
    assert st["phase"].startswith("kept: made by hand with other options ("), st["phase"]
    assert "spin False -> True" in st["phase"] and "map_format 'float32' -> 'int16'" in st["phase"], st["phase"]
    assert phase_file.stat().st_mtime_ns == made  # not recomputed
    assert st["shape"].startswith("from truth")
    assert "s  (" in st["displacement"]  # ran
    rec = json.loads((exp / "results" / ".stages" / "phase.json").read_text())
    assert rec["config"]["spin"] is False and rec["started_by"] == "by hand"

    # Everything current: nothing runs.
    r = _espi3d("run", str(exp), "--shape-from", "truth")
    assert r.returncode == 0, r.stderr[-2000:]
    assert all(v.startswith(("kept", "from truth")) for v in _stages(r.stdout).values()), r.stdout

    # One option of the matching stage changed in run.toml: it and the stages after it rerun.
    toml = tmp_path / "run.toml"
    toml.write_text('shape_from = "truth"\n[matching]\nmax_view_angle_deg = 75.0\n')
    r = _espi3d("run", str(exp), "--config", str(toml))
    assert r.returncode == 0, r.stderr[-2000:]
    st = _stages(r.stdout)
    assert st["phase"].startswith("kept"), st["phase"]
    assert "options changed: max_view_angle_deg 82.0 -> 75.0" in st["matching"], st["matching"]
    for later in ("displacement", "strain", "export", "report"):
        if later in st:
            assert "s  (" in st[later] and "input changed" in st[later], st[later]

    # Naming the option in run.toml redoes the hand-made phase with the requested value.
    toml.write_text('shape_from = "truth"\n[phase]\nspin = true\n[matching]\nmax_view_angle_deg = 75.0\n')
    r = _espi3d("run", str(exp), "--config", str(toml))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "options changed: " in _stages(r.stdout)["phase"] and "spin False -> True" in _stages(r.stdout)["phase"]


def test_print_config_round_trips_and_unknown_keys_are_one_line(tmp_path):
    r = _espi3d("run", "--print-config")
    assert r.returncode == 0, r.stderr
    cfg, named = load_run_config(tomllib.loads(r.stdout))
    assert cfg == RunConfig()
    assert "window" in named["phase"]

    with pytest.raises(ConfigError, match="unknown option 'fused'"):
        load_run_config({"phase": {"fused": True}})
    bad = tmp_path / "old.toml"
    bad.write_text("[displacement]\nmin_modulation = 0.05\n")  # renamed tuple_min_modulation
    r = _espi3d("run", str(tmp_path), "--config", str(bad))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "min_modulation" in r.stderr and str(bad) in r.stderr


def test_out_of_range_options_are_one_line(tmp_path):
    for args, word in ((["--window", "0"], "window"), (["--workers", "0"], "workers"),
                       (["--window-choice", "-1"], "window_choice"), (["--mode", "fast"], "mode")):
        r = _espi3d("phase", str(tmp_path), *args)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert word in r.stderr, r.stderr
