"""``espi3d demo --small`` end to end with the reconstructed shape: the report is its last stage (slow)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def test_demo_ends_with_a_report_on_the_textured_model(tmp_path):
    from espi3d import figures as F
    from espi3d.pipeline import demo
    from espi3d.report import report_path
    from espi3d.report.data import grey01
    from espi3d.results import load_results

    res = demo(tmp_path / "demo", small=True)
    page = report_path(res["results"])
    assert page.is_file() and page.stat().st_size < 50e6
    assert (page.parent / "evaluation.json").is_file()
    text = page.read_text()
    # the shape stage's figures: GCP residuals and the self-calibrated intrinsics
    assert "Ground control points" in text and "Camera intrinsics" in text and 'id="fig-shape"' in text
    with load_results(res["results"]) as r:
        grey = grey01(r)
        assert grey is not None  # the shape stage's mesh carries the texture
        m = F.decimate(r.points_mm, r.faces, r.normals, 8000)
        g = m.sample(grey)
        fig = F.shape_view(m.points_mm, m.faces, m.normals, g, view=(90.0, -90.0))
    faces = fig.axes[0].collections[0].get_facecolors()[:, 0]
    # the painted speckle texture: faces range from dark to light, as the mesh's grey does
    assert np.ptp(faces) > 0.4 and np.ptp(g) > 0.4
