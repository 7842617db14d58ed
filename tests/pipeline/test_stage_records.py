"""A stage is current only with the same options, the same input files and its outputs as written."""

import shutil
from dataclasses import dataclass

from espi3d import records
from espi3d.options import to_mapping


@dataclass(frozen=True)
class Cfg:
    window: int = 5


def _check(results, cfg, inp, out, root):
    return records.check(results, "x", to_mapping(cfg), inputs=[inp], outputs=[out], experiment_root=root)


def test_record_tracks_options_inputs_and_outputs(tmp_path):
    root = tmp_path / "exp"
    results = root / "results"
    results.mkdir(parents=True)
    inp, out = root / "in.txt", results / "out.txt"
    inp.write_text("a")
    assert _check(results, Cfg(), inp, out, root).reason == "no record of a finished run"
    out.write_text("result")
    records.write_record(results, "x", to_mapping(Cfg()), inputs=[inp], outputs=[out], experiment_root=root)
    assert _check(results, Cfg(), inp, out, root)
    other = _check(results, Cfg(window=7), inp, out, root)
    assert not other and other.files_ok and other.config_changes == (("window", 5, 7),)
    inp.write_text("b")  # same size, other content
    changed = _check(results, Cfg(), inp, out, root)
    assert not changed and changed.inputs_changed and "experiment/in.txt" in changed.reason
    inp.write_text("a")
    assert _check(results, Cfg(), inp, out, root)  # content identity, not the modification time
    out.write_text("resul")  # truncated output
    assert "truncated" in _check(results, Cfg(), inp, out, root).reason
    out.unlink()
    assert "missing" in _check(results, Cfg(), inp, out, root).reason


def test_a_moved_experiment_stays_current(tmp_path):
    root = tmp_path / "exp"
    (root / "results").mkdir(parents=True)
    (root / "in.bin").write_bytes(bytes(range(256)) * 4096)
    (root / "results" / "out.bin").write_bytes(b"x" * 1000)
    records.write_record(root / "results", "x", {"a": 1}, inputs=[root / "in.bin"],
                         outputs=[root / "results" / "out.bin"], experiment_root=root)
    moved = tmp_path / "elsewhere" / "exp"
    shutil.copytree(root, moved)
    shutil.rmtree(root)
    assert records.check(moved / "results", "x", {"a": 1}, inputs=[moved / "in.bin"],
                         outputs=[moved / "results" / "out.bin"], experiment_root=moved)


def test_large_files_are_identified_by_sampled_blocks(tmp_path):
    big = tmp_path / "big.bin"
    with open(big, "wb") as f:
        f.truncate((records._WHOLE_MAX) + (1 << 20))
    before = records.file_identity(big)
    with open(big, "r+b") as f:  # rewrite the start (an HDF5 header, say)
        f.write(b"\x01" * 16)
    assert records.file_identity(big) != before


def test_a_toml_view_ignores_the_tables_the_stage_does_not_read(tmp_path):
    root = tmp_path / "exp"
    results = root / "results"
    results.mkdir(parents=True)
    toml, out = root / "experiment.toml", results / "out.txt"
    toml.write_text('format_version = 1\n[espi]\nwavelength_nm = 532.0\n')
    out.write_text("result")

    def check(view):
        return records.check(results, "x", {}, inputs=[view], outputs=[out], experiment_root=root)

    view = records.TomlView(toml, without=("shell",))
    # a record of the whole file's bytes (written before views existed) is current while they are unchanged
    records.write_record(results, "x", {}, inputs=[toml], outputs=[out], experiment_root=root)
    assert check(view)
    records.write_record(results, "x", {}, inputs=[view], outputs=[out], experiment_root=root)
    toml.write_text(toml.read_text() + "\n[shell]\nmax_radius_mm = 4.0\n")
    assert check(view)  # stating the region leaves the stage current...
    assert not records.check(results, "x", {}, inputs=[toml], outputs=[out], experiment_root=root)  # ...the whole file does not
    toml.write_text(toml.read_text().replace("4.0", "3.5"))
    assert check(view)  # correcting it too
    toml.write_text(toml.read_text().replace("532.0", "633.0"))
    changed = check(view)
    assert not changed and changed.inputs_changed and "experiment/experiment.toml" in changed.reason


def test_recorded_runner_takes_results_dir_by_keyword(tmp_path):
    # the runners' documented signature: run_<stage>(experiment, results_dir=None, config=None, ...)
    from dataclasses import dataclass

    from espi3d.records import recorded

    @dataclass(frozen=True)
    class ProbeConfig:
        n: int = 1

    calls = []

    @recorded("probe", inputs=lambda exp, r, **f: [], outputs=lambda exp, r, **f: [])
    def run_probe(experiment, results_dir=None, config=ProbeConfig(), *, overwrite=False, progress=None):
        calls.append(results_dir)
        return results_dir

    class Exp:
        root = tmp_path
        results_dir = tmp_path / "default"

    out = tmp_path / "elsewhere"
    out.mkdir()
    assert run_probe(Exp(), results_dir=out) == out
    assert (out / ".stages" / "probe.json").is_file()
    (tmp_path / "default").mkdir()
    assert run_probe(Exp()) == tmp_path / "default"
