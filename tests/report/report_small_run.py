"""The --small sclera run that the figure and report tests draw from, built once per test session.

The virtual rig's small sclera experiment, its phase, displacement and strain stages, with the
cameras and mesh of ``truth/`` (the shape stage has its own tests and adds ~45 s; the slow test
in test_report_reconstructed.py runs the whole chain with it). Both tests/figures and
tests/report use it; the cache below makes one run serve both folders' fixtures.
"""

from __future__ import annotations

from pathlib import Path

_CACHE: dict[Path, object] = {}


def _report_config():
    from espi3d.report import ReportConfig

    # a square in world x, y and one on cam1's image (320 x 256 px) add the user-polygon regions; 8 of
    # the 12 states on the slider, as a long test's page carries a spread of its states
    return ReportConfig(figure_dpi=60, display_vertices=12000, display_states=8,
                        polygon_world_mm=(-3, -3, 3, -3, 3, 3, -3, 3),
                        polygon_image_px=(130, 100, 190, 100, 190, 150, 130, 150))


REPORT_CONFIG = _report_config()
"""The options of the tests' report (figures at a low dpi to keep the tests short)."""


def small_run(tmp_path_factory):
    """The Experiment of a finished --small sclera run (phase, displacement, strain)."""
    base = Path(tmp_path_factory.getbasetemp())
    if base not in _CACHE:
        from espi3d.displacement import run_displacement
        from espi3d.experiment import load_experiment
        from espi3d.phase.stage import run_phase
        from espi3d.rig import RigConfig, simulate

        root = tmp_path_factory.mktemp("small") / "sclera"
        simulate(root, RigConfig.preset("sclera", small=True))
        exp = load_experiment(root)
        run_phase(exp, exp.results_dir)
        t = exp.truth_dir
        run_displacement(exp, exp.results_dir, cameras_json=t / "cameras.json", mesh_ply=t / "shape.ply")
        try:
            from espi3d.strain.stage import run_strain
        except ImportError:  # strain stage not in this checkout: the strain figures' tests skip
            pass
        else:
            run_strain(exp, exp.results_dir)
        _CACHE[base] = exp
    return _CACHE[base]
