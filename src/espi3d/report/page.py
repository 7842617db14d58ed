"""The report page: one self-contained HTML file (plotly's offline bundle, the data and the
figures inlined; it opens from disk with no server and no network)."""

from __future__ import annotations

import base64
import html
import json
from importlib import resources

import numpy as np

from .payload import FIELDS, quantise

__all__ = ["render_page", "colorscale", "page_data"]

_CSS = """
body { font-family: system-ui, sans-serif; margin: 0 auto; max-width: 1200px; padding: 0 16px; color: #222; }
h1 { font-size: 1.5em; margin: 0.6em 0 0.2em; } h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; margin-top: 1.6em; }
.controls { display: flex; gap: 18px; align-items: center; flex-wrap: wrap; margin: 8px 0; }
.controls input[type=range] { width: 360px; }
#model3d { height: 600px; border: 1px solid #ddd; }
.curves { display: grid; grid-template-columns: 1fr; gap: 8px; }
figure { margin: 12px 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.9em; color: #444; }
table { border-collapse: collapse; font-size: 0.9em; margin: 6px 0 14px; }
td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: left; } th { background: #f3f3f3; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.flag-ok { color: #1a7f37; } .flag-bad { color: #b00020; font-weight: bold; }
"""


def colorscale(name: str, n: int = 11) -> list:
    """A matplotlib colour map as a plotly colorscale (the same colours as the static figures)."""
    import matplotlib

    cm = matplotlib.colormaps[name]
    return [[i / (n - 1), "rgb({:.0f},{:.0f},{:.0f})".format(*(255 * np.array(cm(i / (n - 1))[:3])))] for i in range(n)]


def _b64(a, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype).tobytes()).decode("ascii")


def _clean(obj):
    """JSON-ready: arrays to lists, NaN to None, floats rounded to 6 significant digits."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return None if not np.isfinite(obj) else float(f"{float(obj):.6g}")
    return obj


def page_data(data, *, initial_state: int, initial_field: str, grey=None, eye=(1.25, -1.25, 1.0)) -> dict:
    """The JSON block of the page from a :class:`espi3d.report.payload.ReportData`."""
    m = data.mesh
    arrays = {}
    for name, a in data.arrays.items():
        q = quantise(a)
        q["per_state"] = a.ndim == 2
        arrays[name] = q
    fields = {}
    order = []
    for key, (label, unit, signed) in FIELDS.items():
        if key == "texture":
            if grey is None:
                continue
            lim = (0.0, 1.0)
        elif key in ("abs", "normal", "inplane", "x", "y", "z"):
            lim = data.limits[key]
        elif key in data.arrays:
            lim = data.limits[key]
        else:
            continue
        cmap = "RdBu_r" if signed else ("cividis" if key == "tuple_size" else "viridis")
        fields[key] = {"label": label, "unit": unit, "signed": signed, "cmin": lim[0], "cmax": lim[1],
                       "colorscale": colorscale(cmap)}
        order.append(key)
    if initial_field not in fields:
        raise ValueError(f"field must be one of {order}, got {initial_field!r}")
    quantities = [["mean_normal_nm", "mean u normal"], ["mean_abs_nm", "mean |u|"], ["mean_inplane_nm", "mean |u in-plane|"],
                  ["mean_sigma_nm", "mean |sigma|"]]
    units = {q: "nm" for q, _ in quantities}
    if data.strain_curves:
        for k, lab in (("mean_max_principal", "mean max principal strain"), ("mean_min_principal", "mean min principal strain"),
                       ("mean_area_change", "mean area change")):
            quantities.append([f"strain:{k}", lab])
            units[f"strain:{k}"] = "microstrain"
    strain_curves = {name: {k: (1e6 * np.asarray(v) if k.startswith("mean_") else v) for k, v in c.items()}
                     for name, c in data.strain_curves.items()}
    return _clean({
        "mesh": {"n_vertices": len(m.points_mm), "n_faces": len(m.faces), "points": _b64(m.points_mm, "<f4"),
                 "normals": _b64(m.normals, "<f4"), "faces": _b64(m.faces, "<i4"),
                 "grey": None if grey is None else _b64(np.clip(np.round(255 * m.sample(grey)), 0, 255), "u1")},
        "states": {"time_s": data.time_s, "iop_mmhg": data.iop_mmhg,
                   "display": [int(s) for s in (np.arange(len(data.time_s)) if data.display_states is None
                                                else data.display_states)]},
        "arrays": arrays, "fields": fields, "field_order": order,
        "initial": {"state": int(initial_state), "field": initial_field,
                    "eye": {"x": eye[0], "y": eye[1], "z": eye[2]}},
        "curves": data.curves, "strain_curves": strain_curves,
        "curve_quantities": quantities, "curve_units": units,
    })


def table(rows, header=None) -> str:
    """An HTML table from rows of cells (numbers right-aligned, formatted to 4 significant digits)."""
    def cell(v, tag="td"):
        if isinstance(v, (float, np.floating)):
            return f'<{tag} class="num">{v:.4g}</{tag}>'
        if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            return f'<{tag} class="num">{v}</{tag}>'
        return f"<{tag}>{html.escape(str(v))}</{tag}>"
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(cell(h, "th") for h in header) + "</tr>")
    out += ["<tr>" + "".join(cell(v) for v in r) + "</tr>" for r in rows]
    out.append("</table>")
    return "".join(out)


def render_page(*, title: str, data_json: dict, figures: dict, sections: list) -> str:
    """The whole page.

    Parameters
    ----------
    title : str
    data_json : dict
        From :func:`page_data`.
    figures : dict of str -> (bytes, str)
        PNG bytes and caption of each static figure.
    sections : list of (str, str)
        Heading and HTML body of each table section (metadata, coverage, flags, GCPs, ...).
    """
    import plotly.offline

    js = resources.files("espi3d.report").joinpath("page.js").read_text()
    blob = json.dumps(data_json, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    figs = "".join(
        f'<figure id="fig-{html.escape(k)}"><img alt="{html.escape(cap)}" src="data:image/png;base64,'
        f'{base64.b64encode(png).decode("ascii")}"><figcaption>{html.escape(cap)}</figcaption></figure>'
        for k, (png, cap) in figures.items())
    tables = "".join(f"<h2>{html.escape(h)}</h2>{body}" for h, body in sections)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>{_CSS}</style>
<script>{plotly.offline.get_plotlyjs()}</script>
</head><body>
<h1>{html.escape(title)}</h1>
<section id="viewer"><h2>Displacement on the 3D model</h2>
<div class="controls"><label>field <select id="field"></select></label>
<label>state <input type="range" id="state" min="0" max="0" step="1" value="0"></label>
<span id="state-label"></span></div>
<div id="model3d"></div></section>
<section><h2>Surface means against time and pressure (Fig. 9)</h2>
<p>Hover or click a point to show its state on the model.</p>
<div class="curves"><div id="curves"></div>
<div class="controls"><label>region curves <select id="region-quantity"></select></label></div>
<div id="regions"></div></div></section>
<section id="figures"><h2>Figures</h2>{figs}</section>
{tables}
<script id="espi3d-data" type="application/json">{blob}</script>
<script>{js}</script>
</body></html>
"""
