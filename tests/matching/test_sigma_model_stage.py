"""The opt-in physical sigma model through the displacement stage (espi3d.uncertainty): it only
adds to sigma, drops by its rule, and leaves every kept displacement as the noise model gives it."""

import json

import h5py
import numpy as np
from matching_scene import write_stage_inputs

from espi3d.displacement import DisplacementConfig, run_displacement


def test_physical_sigma_only_adds_and_drops(scene, tmp_path):
    exp = write_stage_inputs(scene, tmp_path)
    for path in (exp.results_dir / "phase").glob("*.h5"):  # as the phase stage says how it filtered
        with h5py.File(path, "r+") as f:
            f.attrs["config_json"] = json.dumps({"filter": "box", "window": 7, "passes": 1})
    files = {}
    for model in ("noise", "physical"):
        p = run_displacement(exp, exp.results_dir, DisplacementConfig(sigma_model=model), overwrite=True)
        files[model] = p.rename(p.with_name(f"displacement-{model}.h5"))
    with h5py.File(files["noise"], "r") as a, h5py.File(files["physical"], "r") as b:
        assert "dropped_uncertain" not in a
        dropped = b["dropped_uncertain"][...]
        grew = 0
        assert dropped.shape == (a["u_nm"].shape[0],) and dropped[0] == 0
        for s in range(1, a["u_nm"].shape[0]):
            u0, u1 = a["u_nm"][s], b["u_nm"][s]
            s0, s1 = a["sigma_nm"][s], b["sigma_nm"][s]
            kept = np.isfinite(u1).all(axis=1)
            lost = np.isfinite(u0).all(axis=1) & ~kept
            assert lost.sum() == dropped[s]
            np.testing.assert_array_equal(u1[kept], u0[kept])
            # sigma grows by a variance term (rounded to 8 significant bits when stored)
            assert np.all(s1[kept] >= s0[kept] * (1 - 2 ** -8))
            assert np.isfinite(u0[kept]).all() and np.isnan(s1[lost]).all()
            grew += int(np.sum(s1[kept] > s0[kept] * (1 + 2 ** -7)))
        assert grew > 0  # the filter-bias term is there where the phase bends
