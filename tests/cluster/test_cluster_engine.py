"""The chain on a real LocalCluster (two worker processes): the same results as the single-process path."""

from __future__ import annotations

import csv
import json
import time

import pytest
from cluster_helpers import STAGES, KillOnce, copy_experiment, espi3d, espi3d_batch, truth_config

from espi3d.engine import content_digest, run_on_dask
from espi3d.evaluate import evaluate
from espi3d.experiment import load_experiment


def test_local_cluster_runs_an_experiment_to_the_single_process_results_and_resumes(small_exp, reference, client, tmp_path):
    exp = copy_experiment(small_exp, tmp_path / "exp")
    res = run_on_dask(exp, None, truth_config(), stages=STAGES, client=client)
    assert [o.stage for o in res["outcomes"]] == list(STAGES)
    assert [o.action for o in res["outcomes"]] == ["ran", "from truth", "ran", "ran"]
    assert content_digest(exp / "results", exp) == reference[1]
    # Each record written by the task that ran the stage, on a worker, not by the client.
    again = run_on_dask(exp, None, truth_config(), stages=STAGES, client=client)
    assert [o.action for o in again["outcomes"]] == ["kept", "from truth", "kept", "kept"]


def test_a_worker_killed_mid_task_is_retried_to_the_same_results(small_exp, reference, client, tmp_path):
    exp = copy_experiment(small_exp, tmp_path / "exp")
    marker = tmp_path / "kill-marker"
    # once matching's temporary output exists, its worker dies with its temporary files and lock
    client.register_plugin(KillOnce("matching-", marker, 0.0, watch=str(exp / "results" / ".matching*")))
    try:
        run_on_dask(exp, None, truth_config(), stages=STAGES[:3], client=client)
    finally:
        client.unregister_worker_plugin(KillOnce.name)
    assert marker.is_file() and marker.with_name(marker.name + ".killed").is_file()
    done = content_digest(exp / "results", exp)
    assert done == {k: v for k, v in reference[1].items() if k in done} and "matching.h5" in done
    assert not [p for p in (exp / "results").iterdir() if p.name.startswith(".matching")]  # no temporary left


def test_a_study_carries_on_past_a_broken_experiment(small_exp, reference, client, tmp_path):
    study = tmp_path / "study"
    for name in ("a", "b"):
        copy_experiment(small_exp, study / name)
    broken = copy_experiment(small_exp, study / "c")
    stack = broken / "espi" / "cam2.h5"
    stack.write_bytes(stack.read_bytes()[:4096])  # a truncated frame stack
    addr = client.scheduler.address
    t0 = time.perf_counter()
    r = espi3d_batch(study, "--scheduler", addr, "--until", "displacement", "--shape-from", "truth", "-q")
    assert r.returncode == 1, r.stderr[-3000:]
    rows = list(csv.DictReader((study / "study.csv").open()))
    assert [row["path"] for row in rows] == ["a", "b", "c"]
    assert [row["status"] for row in rows] == ["ok", "ok", "failed"]
    assert "cam2" in rows[2]["error"] and "\n" not in rows[2]["error"]
    ev = evaluate(load_experiment(small_exp, results_dir=reference[0]), reference[0])  # espi3d evaluate's figures
    for row in rows[:2]:
        assert float(row["coverage_pct"]) == pytest.approx(ev["coverage_pct"], abs=1e-3)
        assert float(row["rms_abs_nm"]) == pytest.approx(ev["rms_abs_nm"], abs=1e-4)
        assert float(row["rms_normal_nm"]) == pytest.approx(ev["rms_normal_nm"], abs=1e-4)
        assert 0 < float(row["wall_s"]) < time.perf_counter() - t0
    for name in ("a", "b"):
        assert content_digest(study / name / "results", study / name) == reference[1]
    # Again, on the local pool of batch itself (no --scheduler): nothing to do for a and b, c still failing.
    r = espi3d_batch(study, "--workers", "1", "--until", "displacement", "--shape-from", "truth", "--json")
    assert r.returncode == 1, r.stderr[-3000:]
    assert [row["status"] for row in json.loads(r.stdout)["rows"]] == ["skipped", "skipped", "failed"]


@pytest.fixture
def cli_main(monkeypatch):
    """``espi3d.cli.main`` in this process, with ``batch`` registered."""
    from espi3d import batch_cli, cli

    if batch_cli not in cli.COMMAND_MODULES:
        monkeypatch.setattr(cli, "COMMAND_MODULES", cli.COMMAND_MODULES + (batch_cli,))
    return cli.main


@pytest.mark.parametrize("make", ["missing", "empty", "csv-twice"])
def test_bad_input_to_batch_is_one_line_exit_2(tmp_path, small_exp, make, cli_main, capsys):
    if make == "missing":
        study = tmp_path / "nowhere"
    elif make == "empty":
        study = tmp_path / "empty"
        study.mkdir()
    else:
        study = tmp_path / "list.csv"
        study.write_text(f"path\n{small_exp}\n{small_exp}/\n")
    assert cli_main(["batch", str(study), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err


def test_batch_follows_the_cli_layout(cli_main):
    import argparse

    from espi3d.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    batch = sub.choices["batch"]
    assert all(a.help and a.help.strip() for a in batch._actions)
    assert {"--json", "-q", "--quiet", "-v", "--verbose", "--out", "--scheduler", "--workers"} <= {
        s for a in batch._actions for s in a.option_strings}
    assert "results folder" in next(a for a in batch._actions if "--out" in a.option_strings).help
    assert "--scheduler" in {s for a in sub.choices["run"]._actions for s in a.option_strings}


def test_run_with_an_unreachable_scheduler_is_one_line(small_exp, cli_main, capsys, monkeypatch):
    import espi3d.engine

    monkeypatch.setattr(espi3d.engine, "CONNECT_TIMEOUT_S", 1.0)  # nothing listens on port 9
    assert cli_main(["run", str(small_exp), "--scheduler", "tcp://127.0.0.1:9", "--out", str(small_exp / "never")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot reach the Dask scheduler") and err.count("\n") == 1, err


@pytest.mark.slow
def test_run_scheduler_full_chain_equals_espi3d_run(small_exp, client, tmp_path):
    """Every stage (strain, exports, report included) through ``espi3d run --scheduler``, at the
    path where ``espi3d run`` ran (the report and the exports write the experiment's path)."""
    exp = copy_experiment(small_exp, tmp_path / "exp")
    assert espi3d("run", exp, "--shape-from", "truth", "-q").returncode == 0
    single = content_digest(exp / "results", exp)
    exp.rename(tmp_path / "single")
    copy_experiment(small_exp, exp)
    r = espi3d("run", exp, "--shape-from", "truth", "--scheduler", client.scheduler.address, "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    stages = json.loads(r.stdout)["stages"]
    assert [s["action"] for s in stages] == ["ran", "from truth"] + ["ran"] * (len(stages) - 2)
    many = content_digest(exp / "results", exp)
    assert many == single, sorted(k for k in single if single[k] != many.get(k))
