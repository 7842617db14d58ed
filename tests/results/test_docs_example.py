"""docs/example.py runs on a results folder and gives the known answer of the synthetic field."""

import runpy
from pathlib import Path

import numpy as np
import pytest
from results_synth import NORMAL_NM_PER_STATE, make_results

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "example.py"


def example_main():
    return runpy.run_path(str(EXAMPLE))["main"]


def test_example_on_synthetic_experiment(tmp_path, capsys):
    exp = tmp_path / "demo"
    make_results(exp / "results")
    (exp / "experiment.toml").write_text("")
    out = example_main()(str(exp))
    # Normal displacement 40 nm per state, pressure 5 mmHg per state: 8 nm/mmHg.
    assert out["slope_nm_per_mmhg"] == pytest.approx(NORMAL_NM_PER_STATE / 5.0, rel=1e-5)
    assert out["manifest"]["main"]["paraview"].is_file() and out["manifest"]["main"]["means_csv"].is_file()
    np.testing.assert_allclose(out["apex_curve"]["mean_normal_nm"][1], NORMAL_NM_PER_STATE, rtol=1e-5)
    assert "open in ParaView" in capsys.readouterr().out


@pytest.mark.slow
def test_example_on_demo_small(tmp_path):
    """The example on a real ``espi3d demo --small`` experiment (minutes: simulation and the whole chain)."""
    vtk = pytest.importorskip("vtk")
    from espi3d.pipeline import demo

    exp = tmp_path / "demo"
    demo(exp, small=True)
    out = example_main()(str(exp))
    assert out["slope_nm_per_mmhg"] > 0  # an inflation: the shell moves outwards as the pressure rises
    reader = vtk.vtkXdmfReader()
    reader.SetFileName(str(out["manifest"]["main"]["paraview"]))
    reader.UpdateInformation()
    times = reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    assert len(times) == len(out["curve"]["time_s"])
