// espi3d report viewer: the 3D model carrying a field (plotly mesh3d), a state slider, a field
// selector and the Fig. 9 curves; every number comes from the JSON block #espi3d-data.
(function () {
  "use strict";
  const T = { start: performance.now() };
  window.espi3dTiming = T;
  const D = JSON.parse(document.getElementById("espi3d-data").textContent);
  T.parsed = performance.now();
  const NO_VALUE = 65535;

  function bytes(s) {
    const b = atob(s);
    const u = new Uint8Array(b.length);
    for (let i = 0; i < b.length; i++) u[i] = b.charCodeAt(i);
    return u.buffer;
  }

  const M = D.mesh;
  const N = M.n_vertices, NF = M.n_faces, S = D.states.time_s.length;
  // the states that carry fields (a long test's page carries a spread of them; the curves keep all)
  const SHOWN = D.states.display || Array.from({ length: S }, (_, i) => i);
  const ROW = new Map(SHOWN.map((s, r) => [s, r]));
  function nearestShown(s) {
    let lo = 0, hi = SHOWN.length - 1;
    while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (SHOWN[mid] <= s) lo = mid; else hi = mid; }
    return Math.abs(SHOWN[hi] - s) < Math.abs(s - SHOWN[lo]) ? SHOWN[hi] : SHOWN[lo];
  }
  const P = new Float32Array(bytes(M.points));
  const NRM = new Float32Array(bytes(M.normals));
  const FACES = new Int32Array(bytes(M.faces));
  const X = new Float32Array(N), Y = new Float32Array(N), Z = new Float32Array(N);
  for (let v = 0; v < N; v++) { X[v] = P[3 * v]; Y[v] = P[3 * v + 1]; Z[v] = P[3 * v + 2]; }
  const G = M.grey ? new Uint8Array(bytes(M.grey)) : null;
  const GREY = new Float32Array(N);
  for (let v = 0; v < N; v++) GREY[v] = G ? G[v] : 190;
  const GREY_SCALE = [[0, "rgb(0,0,0)"], [1, "rgb(255,255,255)"]];

  const cache = {};
  function decoded(name) {
    if (!(name in cache)) {
      const a = D.arrays[name];
      cache[name] = { codes: new Uint16Array(bytes(a.data)), offset: a.offset, scale: a.scale, perState: a.per_state };
    }
    return cache[name];
  }
  function raw(name, s) {
    const a = decoded(name);
    const out = new Float32Array(N);
    const base = a.perState ? ROW.get(s) * N : 0;
    for (let v = 0; v < N; v++) {
      const c = a.codes[base + v];
      out[v] = c === NO_VALUE ? NaN : a.offset + a.scale * c;
    }
    return out;
  }
  // The field's value on every display vertex in state s (NaN: no value; null: the texture alone).
  function field(key, s) {
    if (key === "texture") return null;
    if (key === "x" || key === "y" || key === "z") return raw("u_" + key, s);
    if (key === "abs" || key === "normal" || key === "inplane") {
      const ux = raw("u_x", s), uy = raw("u_y", s), uz = raw("u_z", s);
      const out = new Float32Array(N);
      for (let v = 0; v < N; v++) {
        const a2 = ux[v] * ux[v] + uy[v] * uy[v] + uz[v] * uz[v];
        const un = ux[v] * NRM[3 * v] + uy[v] * NRM[3 * v + 1] + uz[v] * NRM[3 * v + 2];
        out[v] = key === "abs" ? Math.sqrt(a2) : key === "normal" ? un : Math.sqrt(Math.max(a2 - un * un, 0));
      }
      return out;
    }
    return raw(key, s);
  }

  // Faces whose three vertices have a value carry the field; the others show the texture.
  function split(vals) {
    const keep = new Uint8Array(NF);
    let nf = 0;
    if (vals) {
      for (let f = 0; f < NF; f++) {
        if (isFinite(vals[FACES[3 * f]]) && isFinite(vals[FACES[3 * f + 1]]) && isFinite(vals[FACES[3 * f + 2]])) {
          keep[f] = 1; nf++;
        }
      }
    }
    const mk = (n) => [new Int32Array(Math.max(n, 1)), new Int32Array(Math.max(n, 1)), new Int32Array(Math.max(n, 1))];
    const fld = mk(nf), tex = mk(NF - nf);
    let a = 0, b = 0;
    for (let f = 0; f < NF; f++) {
      const t = keep[f] ? fld : tex;
      const idx = keep[f] ? a++ : b++;
      t[0][idx] = FACES[3 * f]; t[1][idx] = FACES[3 * f + 1]; t[2][idx] = FACES[3 * f + 2];
    }
    return { fld: fld, tex: tex, nf: nf };
  }

  const cur = { state: nearestShown(D.initial.state), field: D.initial.field };
  const gd3 = document.getElementById("model3d");
  const title = (s) => "state " + s + ": t = " + D.states.time_s[s].toFixed(1) + " s, IOP = " +
    D.states.iop_mmhg[s].toFixed(1) + " mmHg";

  function traces3d() {
    const meta = D.fields[cur.field];
    const vals = field(cur.field, cur.state);
    const sp = split(vals);
    const inten = new Float32Array(N);
    if (vals) for (let v = 0; v < N; v++) inten[v] = isFinite(vals[v]) ? vals[v] : meta.cmin;
    const lighting = { ambient: 0.55, diffuse: 0.75, specular: 0.05, roughness: 0.9 };
    const texture = {
      type: "mesh3d", name: "texture", x: X, y: Y, z: Z, i: sp.tex[0], j: sp.tex[1], k: sp.tex[2],
      intensity: GREY, intensitymode: "vertex", colorscale: GREY_SCALE, cmin: 0, cmax: 255,
      hoverinfo: "skip", showscale: false, lighting: lighting,
    };
    const unit = meta.unit ? " (" + meta.unit + ")" : "";
    const fieldTrace = {
      type: "mesh3d", name: meta.label, x: X, y: Y, z: Z, i: sp.fld[0], j: sp.fld[1], k: sp.fld[2],
      intensity: inten, intensitymode: "vertex", colorscale: meta.colorscale, cmin: meta.cmin, cmax: meta.cmax,
      colorbar: { title: { text: meta.label + unit, side: "right" }, len: 0.75, thickness: 14 },
      hovertemplate: meta.label + ": %{intensity:.4g}" + (meta.unit ? " " + meta.unit : "") + "<extra></extra>",
      visible: vals !== null && sp.nf > 0, lighting: lighting,
    };
    return [texture, fieldTrace];
  }
  function layout3d() {
    return {
      title: { text: title(cur.state), font: { size: 14 } }, uirevision: "keep",
      margin: { l: 0, r: 0, t: 36, b: 0 }, paper_bgcolor: "white",
      scene: {
        aspectmode: "data", camera: { eye: D.initial.eye },
        xaxis: { title: { text: "x (mm)" } }, yaxis: { title: { text: "y (mm)" } }, zaxis: { title: { text: "z (mm)" } },
      },
    };
  }

  const slider = document.getElementById("state");
  const stateLabel = document.getElementById("state-label");
  const select = document.getElementById("field");
  slider.max = SHOWN.length - 1;
  slider.value = ROW.get(cur.state);
  for (const key of D.field_order) {
    const o = document.createElement("option");
    o.value = key; o.textContent = D.fields[key].label + (D.fields[key].unit ? " (" + D.fields[key].unit + ")" : "");
    select.appendChild(o);
  }
  select.value = cur.field;

  function markers() {
    const s = cur.state;
    const line = (xref, x) => ({ type: "line", xref: xref, yref: "paper", x0: x, x1: x, y0: 0, y1: 1,
      line: { color: "rgba(200,0,0,0.6)", width: 1.5, dash: "dot" } });
    return [line("x", D.states.time_s[s]), line("x2", D.states.iop_mmhg[s])];
  }
  function redraw3d() {
    stateLabel.textContent = title(cur.state);
    return Plotly.react(gd3, traces3d(), layout3d(), { responsive: true, displaylogo: false });
  }
  function setState(s) {
    s = nearestShown(Math.max(0, Math.min(S - 1, Math.round(Number(s)))));
    if (s === cur.state && gd3.data) return Promise.resolve();
    cur.state = s;
    slider.value = ROW.get(s);
    const curves = document.getElementById("curves");
    if (curves.data) Plotly.relayout(curves, { shapes: markers() });
    return redraw3d();
  }
  function setField(key) {
    if (!(key in D.fields)) throw new Error("no field " + key);
    cur.field = key;
    select.value = key;
    return redraw3d();
  }
  slider.addEventListener("input", () => setState(SHOWN[Number(slider.value)]));
  select.addEventListener("change", () => setField(select.value));

  // --- Fig. 9 curves ---------------------------------------------------------------------------
  const COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"];
  function branches(c) {
    const up = [], down = [];
    c.loading.forEach((l, i) => (l ? up : down).push(i));
    const out = [["loading", up]];
    if (down.length) out.push(["unloading", up.length ? [up[up.length - 1]].concat(down) : down]);
    return out;
  }
  function curveTraces(c, key, stdKey, label, colour, xkey, axis, legend) {
    const out = [];
    for (const [branch, idx] of branches(c)) {
      const x = idx.map((i) => c[xkey][i]), y = idx.map((i) => c[key][i]);
      if (stdKey) {
        // null (no covered vertex in that state) stays a gap, not a zero
        const off = (i, sign) => (c[key][i] === null || c[stdKey][i] === null ? null : c[key][i] + sign * c[stdKey][i]);
        const lo = idx.map((i) => off(i, -1)), hi = idx.map((i) => off(i, 1));
        out.push({ x: x.concat(x.slice().reverse()), y: hi.concat(lo.reverse()), fill: "toself", type: "scatter",
          mode: "lines", line: { width: 0 }, fillcolor: colour, opacity: 0.15, hoverinfo: "skip",
          showlegend: false, xaxis: axis, yaxis: "y" });
      }
      out.push({ x: x, y: y, type: "scatter", mode: "lines+markers", name: label + (branches(c).length > 1 ? ", " + branch : ""),
        line: { color: colour, dash: branch === "loading" ? "solid" : "dash" }, marker: { size: 5 },
        error_y: c.mean_sigma_nm && stdKey ? { type: "data", array: idx.map((i) => c.mean_sigma_nm[i]), thickness: 1, width: 2, color: colour } : undefined,
        customdata: idx, showlegend: legend, xaxis: axis, yaxis: "y", meta: key + ":" + branch,
        hovertemplate: "state %{customdata}<br>" + label + ": %{y:.2f}<extra></extra>" });
    }
    return out;
  }
  function bindStates(gd) {
    const go = (ev) => { const p = ev.points && ev.points[0]; if (p && p.customdata !== undefined) setState(p.customdata); };
    gd.on("plotly_click", go);
    gd.on("plotly_hover", go);
  }
  // The curves are drawn after the model's first frame (the page's first view is the model).
  function drawCurves() {
    const whole = D.curves["whole surface"];
    let ct = [];
    [["mean_abs_nm", "std_abs_nm", "mean |u|"], ["mean_normal_nm", "std_normal_nm", "mean u normal"]].forEach(([k, sk, lab], n) => {
      ct = ct.concat(curveTraces(whole, k, sk, lab, COLOURS[n], "time_s", "x", true));
      ct = ct.concat(curveTraces(whole, k, sk, lab, COLOURS[n], "iop_mmhg", "x2", false));
    });
    const curvesDiv = document.getElementById("curves");
    const first = Plotly.newPlot(curvesDiv, ct, {
      margin: { l: 60, r: 10, t: 30, b: 50 }, height: 360, hovermode: "closest", shapes: markers(),
      title: { text: "whole shell (band: spread, 1 SD; bars: mean sigma)", font: { size: 13 } },
      xaxis: { domain: [0, 0.47], title: { text: "time (s)" } }, xaxis2: { domain: [0.53, 1], title: { text: "IOP (mmHg)" }, anchor: "y" },
      yaxis: { title: { text: "displacement (nm)" } }, legend: { orientation: "h", y: -0.25 },
    }, { responsive: true, displaylogo: false }).then(() => bindStates(curvesDiv));

    const regionDiv = document.getElementById("regions");
    const regionSelect = document.getElementById("region-quantity");
    function regionPlot() {
      const q = regionSelect.value;
      const src = q.startsWith("strain:") ? D.strain_curves : D.curves;
      const key = q.replace("strain:", "");
      let tr = [];
      Object.keys(src).forEach((name, n) => {
        tr = tr.concat(curveTraces(src[name], key, null, name, COLOURS[n % COLOURS.length], "iop_mmhg", "x", true)
          .map((t) => Object.assign(t, { legendgroup: name, showlegend: t.line.dash === "solid" })));
      });
      const unit = D.curve_units[q] || "";
      return Plotly.react(regionDiv, tr, {
        margin: { l: 60, r: 10, t: 30, b: 50 }, height: 360, hovermode: "closest",
        title: { text: "by region", font: { size: 13 } }, xaxis: { title: { text: "IOP (mmHg)" } },
        yaxis: { title: { text: regionSelect.options[regionSelect.selectedIndex].text + " (" + unit + ")" } },
      }, { responsive: true, displaylogo: false });
    }
    for (const [value, label] of D.curve_quantities) {
      const o = document.createElement("option");
      o.value = value; o.textContent = label;
      regionSelect.appendChild(o);
    }
    regionSelect.addEventListener("change", regionPlot);
    return Promise.all([first, regionPlot().then(() => bindStates(regionDiv))]);
  }

  window.espi3dReport = {
    setState: setState, setField: setField, get: () => ({ state: cur.state, field: cur.field }),
    colorbarTitle: () => (gd3.data && gd3.data[1].colorbar.title.text) || "",
    fields: D.field_order.slice(), nStates: S, shownStates: SHOWN.slice(),
  };
  redraw3d().then(() => {
    T.model = performance.now();
    // the first frame is on screen after the next two animation frames
    requestAnimationFrame(() => requestAnimationFrame(() => {
      window.espi3dFirstFrameMs = performance.now();
      drawCurves().then(() => {
        T.curves = performance.now();
        document.body.dataset.ready = "1";
      });
    }));
  });
})();
