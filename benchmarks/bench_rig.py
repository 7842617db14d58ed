"""Benchmark of the virtual rig's hot paths (run: python benchmarks/bench_rig.py [--json] [--full]).

Times, after a warm-up (numba compilation), the median of a few repeats of:

* ``camera_rays``: back-projecting every pixel (compiled Newton undistortion) vs the baseline
  ``espi3d.camera.Camera.pixel_to_ray`` (NumPy, numerical Jacobian) on the same pixels;
* ``render_view``: one supersampled multi-view image;
* ``espi_state``: the four ESPI frames of one state of one camera.

``--full`` uses the default 1280x1024 rig, else the --small one.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from espi3d.rig import RigConfig
from espi3d.rig.espi import EspiCamera
from espi3d.rig.render import camera_rays, make_cameras, pixel_rays, position_camera, render_view
from espi3d.rig.specimens import build_specimen


def _median_time(fn, repeats=3):
    fn()  # warm-up: numba compilation, caches
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--full", action="store_true", help="default 1280x1024 rig instead of --small")
    args = ap.parse_args(argv)
    cfg = RigConfig.preset("sclera", small=not args.full)
    spec = build_specimen(cfg.specimen)
    cam = make_cameras(cfg, spec)[0]
    rows = np.arange(min(cam.height, 64))
    xy = np.stack(np.meshgrid(np.arange(cam.width) + 0.5, rows + 0.5), axis=-1).reshape(-1, 2)
    t_rays = _median_time(lambda: camera_rays(cam, xy))
    t_rays_base = _median_time(lambda: cam.pixel_to_ray(xy))
    rays = pixel_rays(cam, supersampling=cfg.supersampling).astype(np.float32)
    cam_p = position_camera(cam, 30.0)
    t_render = _median_time(lambda: render_view(cfg, spec, cam_p, rays, np.random.default_rng(0)))
    gen = EspiCamera(cfg, spec, cam, 0)
    t_espi = _median_time(lambda: gen.frames(5, 20.0))
    res = {
        "meta": {"python": platform.python_version(), "machine": platform.machine(), "numpy": np.__version__,
                 "size": [cam.width, cam.height], "supersampling": cfg.supersampling},
        "camera_rays_s": t_rays,
        "camera_rays_baseline_pixel_to_ray_s": t_rays_base,
        "camera_rays_speedup": t_rays_base / t_rays,
        "rays_per_s": len(xy) / t_rays,
        "render_view_s": t_render,
        "render_samples_per_s": cam.width * cam.height * cfg.supersampling**2 / t_render,
        "espi_state_s": t_espi,
    }
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for k, v in res.items():
            print(f"{k:40s} {v}")


if __name__ == "__main__":
    main()
