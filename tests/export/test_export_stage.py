"""run_export and `espi3d export`: manifest, up-to-date skip, format and state choice, errors, output lines."""

import json

import h5py
import pytest
from results_synth import make_results

from espi3d.errors import Espi3dError
from espi3d.export import ExportConfig, read_manifest, run_export
from espi3d.cli import build_parser


def test_manifest_lists_every_file(exported):
    _, out = exported
    m = read_manifest(out)
    assert set(m["files"]) == {"paraview", "csv", "ply", "fe", "matlab"}
    assert m["states"] == [1, 3]
    for paths in m["files"].values():
        assert paths and all(p.is_file() and out in p.parents for p in paths)
    assert m["main"]["paraview"].name == "displacement.xdmf" and m["main"]["means_csv"].name == "means.csv"


def test_skip_when_up_to_date_and_rewrite_on_change(tmp_path):
    results = make_results(tmp_path / "results", n_side=5, strain=False)
    cfg = ExportConfig(formats=("csv",))
    out = run_export(None, results, cfg)
    means = out / "csv" / "means.csv"
    stamp = means.stat().st_mtime_ns
    assert run_export(None, results, cfg) == out and means.stat().st_mtime_ns == stamp
    run_export(None, results, cfg, overwrite=True)
    assert means.stat().st_mtime_ns != stamp
    run_export(None, results, ExportConfig(formats=("csv", "ply"), ply_state=1))
    assert set(read_manifest(out)["files"]) == {"csv", "ply"}
    assert (out / "ply" / "state_001.ply").is_file()
    assert not any(p.name.endswith(".part") for p in out.rglob("*"))
    # The stage's record (espi3d.records) is what espi3d run checks: current now, stale when an
    # input changes.
    from espi3d import records
    from espi3d.export.stage import export_inputs, export_outputs
    from espi3d.options import to_mapping

    cfg2 = ExportConfig(formats=("csv", "ply"), ply_state=1)

    def chk():
        return records.check(results, "export", to_mapping(cfg2), inputs=export_inputs(None, results),
                             outputs=export_outputs(None, results))

    assert chk().current
    with h5py.File(results / "displacement.h5", "a") as f:
        f.attrs["note"] = "edited"
    assert not chk().current and "input changed: results/displacement.h5" in chk().reason
    stamp = means.stat().st_mtime_ns
    run_export(None, results, cfg2)
    assert means.stat().st_mtime_ns != stamp and chk().current


def test_bad_options(tmp_path):
    results = make_results(tmp_path / "results", n_side=5, strain=False)
    with pytest.raises(ValueError, match="allowed: paraview"):
        ExportConfig(formats=("vtk",))
    assert ExportConfig(formats="paraview, CSV").formats == ("paraview", "csv")  # as a flag or TOML string gives it
    with pytest.raises(Espi3dError, match=r"state 9 out of range.*4 states"):
        run_export(None, results, ExportConfig(formats=("csv",), states="1,9"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(Espi3dError, match="no displacement.h5"):
        run_export(None, tmp_path / "empty")


def run_cli(argv):
    args = build_parser().parse_args(argv)
    return args.func(args)


def test_cli_prints_what_it_wrote(tmp_path, capsys):
    exp = tmp_path / "exp"
    make_results(exp / "results", n_side=5)
    (exp / "experiment.toml").write_text("")
    assert run_cli(["export", str(exp), "--format", "paraview,csv", "--states", "all"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(ln.startswith("paraview") and ln.endswith("displacement.xdmf") for ln in lines)
    assert sum(ln.startswith("csv") for ln in lines) == 5  # means + 4 states
    assert lines[-1] == f"per-state means: {exp / 'results' / 'exports' / 'csv' / 'means.csv'}"
    assert run_cli(["export", str(exp), "--format", "paraview,csv", "--states", "all", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["main"]["paraview"].endswith("displacement.xdmf")
    with pytest.raises(Espi3dError, match="unknown export format"):
        run_cli(["export", str(exp), "--format", "stl"])


def test_experiment_object_gives_folder_and_mat_name(tmp_path):
    """run_export takes an Experiment (duck-typed here: root and results_dir) as the pipeline passes it."""
    from types import SimpleNamespace

    results = make_results(tmp_path / "elsewhere" / "res", n_side=5, strain=False)
    exp = SimpleNamespace(root=tmp_path / "cornea_01", results_dir=results)
    out = run_export(exp, config=ExportConfig(formats=("matlab",)))
    assert out == results / "exports"
    assert [p.name for p in read_manifest(out)["files"]["matlab"]] == ["cornea_01.mat"]


def test_ply_state_out_of_range(tmp_path):
    results = make_results(tmp_path / "results", n_side=5, strain=False)
    with pytest.raises(Espi3dError, match="state -5 out of range"):
        run_export(None, results, ExportConfig(formats=("ply",), ply_state=-5))
