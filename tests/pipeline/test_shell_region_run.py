"""The specimen region through the chain: displacement.h5 ``shell``, coverage over the shell as
``run`` prints it, the results API's means over the shell, and the ParaView series' point data."""

import json
import shutil

import h5py
import numpy as np

from conftest import espi3d


def test_a_stated_region_is_what_run_covers_and_averages(tiny, tmp_path):
    exp = tmp_path / "exp"
    shutil.copytree(tiny, exp)
    toml = exp / "experiment.toml"
    toml.write_text(toml.read_text() + "\n[shell]\nmax_radius_mm = 4.0\n")  # a disk about the table axis
    r = espi3d("run", exp, "--shape-from", "truth")
    assert r.returncode == 0, r.stderr[-2000:]
    with h5py.File(exp / "results" / "displacement.h5") as f:
        shell = f["shell"][:] > 0
        pts = f["points_mm"][:]
        tsize = f["tuple_size"][:]
        area = f["vertex_area_mm2"][:]
        cov = json.loads(f.attrs["coverage_json"])
        u_last = f["u_nm"][-1]
    radius = np.hypot(pts[:, 0], pts[:, 1])
    # the truth mesh has no labels: the region is the statement alone
    np.testing.assert_array_equal(shell, radius <= 4.0)
    assert 0.05 < shell.mean() < 0.95
    with h5py.File(exp / "results" / "displacement.h5") as f:
        measured = np.isfinite(f["u_nm"][1:]).all(axis=2).any(axis=0)  # a displacement in some deformed state
    want = 100 * area[shell & (tsize >= 3) & measured].sum() / area[shell].sum()
    assert abs(cov["shell"]["coverage_pct"] - want) < 1e-9
    with_tuple = 100 * area[shell & (tsize >= 3)].sum() / area[shell].sum()
    assert abs(cov["shell"]["with_tuple"]["coverage_pct"] - with_tuple) < 1e-9
    assert f"coverage: {cov['shell']['coverage_pct']:.1f}% of the shell" in r.stdout, r.stdout[-1500:]

    from espi3d.results import load_results

    with load_results(exp) as res:
        np.testing.assert_array_equal(res.shell, shell)
        m = res.mean_curve()
        ok = shell & np.isfinite(u_last).all(1)
        want_abs = np.average(np.linalg.norm(u_last[ok].astype(np.float64), axis=1), weights=area[ok])
        assert abs(m["mean_abs_nm"][-1] - want_abs) < 1e-3 * want_abs  # over the shell, not the whole mesh
        every = res.mean_curve(np.ones(res.n_vertices, bool))
        assert every["covered_area_mm2"][-1] > m["covered_area_mm2"][-1]
    xdmf = (exp / "results" / "exports" / "paraview" / "displacement.xdmf").read_text()
    assert 'Name="shell"' in xdmf

    # Correcting the statement redoes what reads the region, not the phase or the matching before it.
    toml.write_text(toml.read_text().replace("max_radius_mm = 4.0", "max_radius_mm = 3.0"))
    r = espi3d("run", exp, "--shape-from", "truth", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    action = {s["stage"]: s["action"] for s in json.loads(r.stdout)["stages"]}
    assert action["phase"] != "ran" and action["matching"] != "ran" and action["displacement"] == "ran", action
    with h5py.File(exp / "results" / "displacement.h5") as f:
        np.testing.assert_array_equal(f["shell"][:] > 0, radius <= 3.0)
