"""The former page: plotly.js's ``scatter3d`` draws the points (kept as the benchmark's baseline).

``benchmarks/viewer_load.py`` opens this page and the point renderer's page
(:mod:`logosp.viewer.page`) built from the same payload, side by side in one run, so that the
speed-up it reports is measured, not remembered. ``logosp view`` no longer writes it.
"""

import re

PAGE_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>@@TITLE@@</title>
<style>@@CSS@@</style>
</head>
<body class="dark">
<div id="app">
  <div id="plot-wrap">
    <div id="plot"></div>
    <div id="loading">Loading points...</div>
  </div>
  <aside id="panel">
    <h1 id="title"></h1>
    <div id="summary" class="note"></div>
    <div class="row"><label for="mode">Colour</label><select id="mode"></select></div>
    <div class="row" id="pattern-row"><label for="pattern">Pattern</label>
      <select id="pattern"></select></div>
    <div class="row"><label for="size">Point size</label>
      <input id="size" type="range" min="1" max="12" step="0.5"><span id="size-val"></span></div>
    <div class="row"><label for="budget">Points shown</label>
      <input id="budget" type="range" min="0" step="1"><span id="budget-val"></span></div>
    <div class="row"><label for="clip">Clip above</label>
      <input id="clip" type="range" min="0" max="100" step="1" value="100"><span id="clip-val"></span></div>
    <p id="budget-note" class="note"></p>
    <div class="row buttons">
      <button id="reset" title="R">Reset view</button>
      <button id="view-top" title="T">Top</button>
      <button id="view-front" title="F">Front</button>
      <button id="ortho" title="O">Orthographic</button>
      <button id="axes" title="A">Axes</button>
      <button id="background" title="B">Background</button>
    </div>
    <div class="row"><label for="drag">Drag</label><select id="drag">
      <option value="turntable">turntable (z up)</option>
      <option value="orbit">orbit (free)</option>
      <option value="pan">pan</option><option value="zoom">zoom</option></select></div>
    <h2 id="legend-title">Legend</h2>
    <div id="legend"></div>
    <h2>Selected point</h2>
    <div id="info" class="note">Click a point to see its class, superpoint and coordinates.</div>
    <details id="about" open><summary>About this scene</summary><div id="notes"></div></details>
    <details id="help"><summary>Mouse and keys</summary>
      <p class="note">Left drag: rotate. Right drag or Shift+drag: pan. Wheel: zoom.
      Double click: reset. Keys: 1-6 colour modes, + / - point size, [ / ] previous / next
      pattern, R reset view, T top, F front, O orthographic, A axes, B background.
      Click a legend entry to hide or show that class; 'clip above' hides
      points above a height (the ceiling of a room).</p></details>
  </aside>
</div>
<script type="application/json" id="logosp-data">@@DATA@@</script>
<script>window.PlotlyConfig = {MathJaxConfig: 'local'};</script>
<script>@@PLOTLYJS@@</script>
<script>@@APPJS@@</script>
</body>
</html>
"""

PAGE_CSS = """
html, body { margin: 0; height: 100%; font: 13px/1.4 system-ui, -apple-system, "Segoe UI",
  Roboto, sans-serif; }
body.dark { background: #1b1d21; color: #e6e6e6; }
body.light { background: #ffffff; color: #1b1d21; }
#app { display: flex; height: 100vh; }
#plot-wrap { position: relative; flex: 1 1 auto; min-width: 0; }
#plot { position: absolute; inset: 0; }
#loading { position: absolute; left: 50%; top: 45%; transform: translate(-50%, -50%);
  font-size: 16px; opacity: 0.8; }
#panel { flex: 0 0 300px; overflow-y: auto; padding: 10px 14px; box-sizing: border-box;
  border-left: 1px solid rgba(128, 128, 128, 0.35); }
h1 { font-size: 16px; margin: 2px 0 6px; word-break: break-all; }
h2 { font-size: 13px; margin: 12px 0 4px; text-transform: uppercase; letter-spacing: .04em;
  opacity: .75; }
.row { display: flex; align-items: center; gap: 6px; margin: 5px 0; flex-wrap: wrap; }
.row label { flex: 0 0 84px; }
.row select, .row input[type=range] { flex: 1 1 120px; min-width: 0; }
.buttons button { flex: 1 1 30%; }
button, select { font: inherit; }
body.dark button, body.dark select { background: #2b2e34; color: #e6e6e6;
  border: 1px solid #4a4e57; border-radius: 3px; }
button.on { outline: 2px solid #5b9bd5; }
.note { font-size: 12px; opacity: .8; margin: 4px 0; }
#legend .entry { display: flex; align-items: center; gap: 6px; cursor: pointer;
  padding: 1px 2px; border-radius: 2px; }
#legend .entry:hover { background: rgba(128, 128, 128, .2); }
#legend .entry.off { opacity: .35; text-decoration: line-through; }
#legend .entry.absent { opacity: .5; }
#legend .sw { flex: 0 0 14px; height: 14px; border-radius: 2px;
  border: 1px solid rgba(128, 128, 128, .6); }
#legend .nm { flex: 1 1 auto; }
#legend .val { flex: 0 0 auto; font-variant-numeric: tabular-nums; opacity: .85; }
#legend .bar { height: 14px; border-radius: 2px; margin: 4px 0; }
#legend .ticks { display: flex; justify-content: space-between; font-size: 11px; }
details { margin: 10px 0 0; } summary { cursor: pointer; opacity: .85; }
#info table { border-collapse: collapse; }
#info td { padding: 0 6px 0 0; vertical-align: top; }
"""

PAGE_JS = r"""
(function () {
"use strict";
var D = JSON.parse(document.getElementById("logosp-data").textContent);
var T0 = performance.now();
var viewer = window.logospViewer = {ready: false, timings: {}, error: null, data: D};

function dec(s, T) {
  var b = atob(s), u = new Uint8Array(b.length);
  for (var i = 0; i < b.length; i++) u[i] = b.charCodeAt(i);
  return new T(u.buffer);
}
function intArray(key) {
  return D[key] ? dec(D[key], D[key + "_dtype"] === "int32" ? Int32Array : Int16Array) : null;
}
var N = D.n_embedded;
var xyz = dec(D.xyz, Float32Array);
var X = new Float32Array(N), Y = new Float32Array(N), Z = new Float32Array(N);
for (var i = 0; i < N; i++) { X[i] = xyz[3 * i]; Y[i] = xyz[3 * i + 1]; Z[i] = xyz[3 * i + 2]; }
xyz = null;
var ORDER = dec(D.order, Int32Array);
var RGB = D.rgb ? dec(D.rgb, Uint8Array) : null;
var LAB = {prediction: intArray("prediction"), ground_truth: intArray("ground_truth")};
var SP = D.superpoints ? dec(D.superpoints, Int32Array) : null;
var SP_PAL = D.sp_palette ? dec(D.sp_palette, Uint8Array) : null;
var PAT = D.patterns ? dec(D.patterns, Float32Array) : null;
var NPAT = D.n_patterns || 0;
var PAL = D.palette;
var NONE = "rgb(110,110,110)";
viewer.timings.decode_ms = performance.now() - T0;

var gd = document.getElementById("plot");
var state = {mode: D.modes[0][0], pattern: 0, size: D.point_size, shown: D.budget,
             hidden: {prediction: {}, ground_truth: {}}, dark: true, axes: false,
             ortho: false, selected: -1, clip: 100};
var shownIdx = null;   // null: the first state.shown points; else the drawn indices
var colourCache = {};

function fmt(n) { return n.toLocaleString("en-US"); }
function pct(v) { return v === null || v === undefined ? "-" : (100 * v).toFixed(1) + " %"; }
function rgbStr(c) { return "rgb(" + c[0] + "," + c[1] + "," + c[2] + ")"; }
function esc(s) {
  return String(s).replace(/[&<>"]/g, function (c) {
    return {"&": "&amp;", "<": "&lt;", ">": "&gt;", "\"": "&quot;"}[c]; });
}
function labelNames(mode) { return mode === "prediction" ? D.prediction_names : D.class_names; }
function labelColour(k) { return k < 0 ? NONE : rgbStr(PAL[k % PAL.length]); }

// Diverging blue - grey - red for pattern values (sign is arbitrary: an eigenvector's).
function diverging(t) {  // t in [-1, 1]
  var a = [59, 76, 192], m = [221, 221, 221], b = [180, 4, 38], s = Math.min(1, Math.abs(t));
  var e = t < 0 ? a : b, c = [0, 0, 0];
  for (var j = 0; j < 3; j++) c[j] = Math.round(m[j] + (e[j] - m[j]) * s);
  return c;
}
function sequential(t) {  // t in [0, 1]: dark blue -> yellow (height)
  var stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  var x = Math.max(0, Math.min(1, t)) * (stops.length - 1), k = Math.min(stops.length - 2,
    Math.floor(x)), f = x - k, c = [0, 0, 0];
  for (var j = 0; j < 3; j++) c[j] = Math.round(stops[k][j] + (stops[k + 1][j] - stops[k][j]) * f);
  return c;
}
function patternScale(k) {
  var m = 0;
  for (var s = 0; s * NPAT + k < PAT.length; s++) m = Math.max(m, Math.abs(PAT[s * NPAT + k]));
  return m > 0 ? m : 1;
}

var ZLO = Infinity, ZHI = -Infinity;
for (var zi = 0; zi < N; zi++) { if (Z[zi] < ZLO) ZLO = Z[zi]; if (Z[zi] > ZHI) ZHI = Z[zi]; }
function colourFn(mode, k) {
  // The colour string of point i in a mode (look-up tables built once per mode).
  if (mode === "rgb") return function (i) {
    return "rgb(" + RGB[3 * i] + "," + RGB[3 * i + 1] + "," + RGB[3 * i + 2] + ")"; };
  if (mode === "prediction" || mode === "ground_truth") {
    var lab = LAB[mode], lut = PAL.map(rgbStr);
    return function (i) { var v = lab[i]; return v < 0 ? NONE : lut[v % lut.length]; };
  }
  if (mode === "superpoints") {
    var n = SP_PAL.length / 3, spl = new Array(n);
    for (var j = 0; j < n; j++) spl[j] = "rgb(" + SP_PAL[3 * j] + "," + SP_PAL[3 * j + 1] + "," + SP_PAL[3 * j + 2] + ")";
    return function (i) { var v = SP[i]; return v < 0 ? NONE : spl[v % n]; };
  }
  if (mode === "patterns") {
    var scale = patternScale(k), cache = {};
    return function (i) {
      var v = SP[i];
      if (v < 0) return NONE;
      if (!(v in cache)) cache[v] = rgbStr(diverging(PAT[v * NPAT + k] / scale));
      return cache[v];
    };
  }
  var lut2 = [];
  for (var q = 0; q < 64; q++) lut2.push(rgbStr(sequential(q / 63)));
  return function (i) { return lut2[Math.round(63 * (Z[i] - ZLO) / Math.max(ZHI - ZLO, 1e-9))]; };
}
function colours(mode, k, upto) {
  // Colours of the first `upto` points, extended on demand: only drawn points are coloured.
  var key = mode === "patterns" ? mode + ":" + k : mode, e = colourCache[key];
  if (!e) e = colourCache[key] = {c: [], n: 0, f: colourFn(mode, k)};
  if (e.n < upto) {
    var t = performance.now();
    for (var i = e.n; i < upto; i++) e.c[i] = e.f(i);
    e.n = upto;
    viewer.timings["colours_" + key + "_ms"] = performance.now() - t;
  }
  return e.c;
}

function hiddenSet() {
  var h = state.hidden[state.mode];
  return h && Object.keys(h).length ? h : null;
}
function buildIndex() {
  // Hidden classes (legend clicks) and the height clip (e.g. to look into a room from above).
  var h = hiddenSet(), clip = state.clip < 100;
  if (!h && !clip) return null;
  var lab = LAB[state.mode], idx = new Int32Array(state.shown), m = 0;
  var zmax = ZLO + (ZHI - ZLO) * state.clip / 100;
  for (var i = 0; i < state.shown; i++) {
    if (h && h[lab[i]]) continue;
    if (clip && Z[i] > zmax) continue;
    idx[m++] = i;
  }
  return idx.subarray(0, m);
}

function baseTrace() {
  var c = colours(state.mode, state.pattern, state.shown), x, y, z, col;
  shownIdx = buildIndex();
  if (!shownIdx) {
    x = X.subarray(0, state.shown); y = Y.subarray(0, state.shown); z = Z.subarray(0, state.shown);
    col = c.slice(0, state.shown);
  } else {
    var m = shownIdx.length;
    x = new Float32Array(m); y = new Float32Array(m); z = new Float32Array(m); col = new Array(m);
    for (var j = 0; j < m; j++) { var i = shownIdx[j]; x[j] = X[i]; y[j] = Y[i]; z[j] = Z[i]; col[j] = c[i]; }
  }
  // "square" markers are two triangles each; plotly's default circle is many more.
  return {type: "scatter3d", mode: "markers", x: x, y: y, z: z, hoverinfo: "none",
          showlegend: false, marker: {size: state.size, color: col, symbol: "square",
          line: {width: 0}, opacity: 1}};
}
function selTrace() {
  var i = state.selected, on = i >= 0;
  return {type: "scatter3d", mode: "markers", x: on ? [X[i]] : [], y: on ? [Y[i]] : [],
          z: on ? [Z[i]] : [], hoverinfo: "none", showlegend: false,
          marker: {size: Math.max(8, 3 * state.size), color: "rgba(0,0,0,0)", symbol: "circle-open",
                   line: {width: 3, color: "#ff2bd6"}}};
}

var ext = D.extent, big = Math.max(ext[0], ext[1], ext[2], 1e-9);
var HOME = {eye: {x: -1.15, y: -1.45, z: 1.05}, up: {x: 0, y: 0, z: 1},
            center: {x: 0, y: 0, z: -0.1}, projection: {type: "perspective"}};
function axis(visible) {
  var col = state.dark ? "#6b7080" : "#b5b8bf";
  return {visible: visible, showbackground: false, gridcolor: col, zerolinecolor: col,
          color: state.dark ? "#c8c8c8" : "#333333", title: {text: ""}};
}
function layout() {
  var bg = state.dark ? "#1b1d21" : "#ffffff";
  return {paper_bgcolor: bg, plot_bgcolor: bg, margin: {l: 0, r: 0, t: 0, b: 0},
          showlegend: false, uirevision: "keep", hovermode: "closest",
          scene: {bgcolor: bg, aspectmode: "data", dragmode: document.getElementById("drag").value,
                  uirevision: "keep", camera: JSON.parse(JSON.stringify(HOME)),
                  xaxis: axis(state.axes), yaxis: axis(state.axes), zaxis: axis(state.axes)}};
}
var CONFIG = {displaylogo: false, responsive: true, scrollZoom: true,
              modeBarButtonsToRemove: ["sendDataToCloud"],
              toImageButtonOptions: {filename: D.name}};

var drawing = Promise.resolve();
function draw() {
  var t = performance.now();
  drawing = drawing.then(function () {
    var lay = layout();
    // Keep the user's camera across redraws (uirevision keeps it; don't overwrite it).
    if (gd._fullLayout && gd._fullLayout.scene) delete lay.scene.camera;
    return Plotly.react(gd, [baseTrace(), selTrace()], lay, CONFIG);
  }).then(function () {
    viewer.timings.last_draw_ms = performance.now() - t;
    updateBudgetText();
  });
  return drawing;
}
function relayout(upd) { drawing = drawing.then(function () { return Plotly.relayout(gd, upd); }); return drawing; }

// ------------------------------------------------------------------------- panel
document.getElementById("title").textContent = D.name;
document.getElementById("summary").textContent = fmt(D.n_points) + " points" +
  (D.metrics ? "; prediction on this scene: mIoU " + pct(D.metrics.mIoU) + ", OA " +
   pct(D.metrics.OA) + ", mAcc " + pct(D.metrics.mAcc) : "");
var notes = document.getElementById("notes"), notesHtml = "";
D.notes.forEach(function (s) { notesHtml += "<p class='note'>" + esc(s) + "</p>"; });
notes.innerHTML = notesHtml;

var modeSel = document.getElementById("mode");
D.modes.forEach(function (m, k) {
  var o = document.createElement("option"); o.value = m[0]; o.textContent = (k + 1) + "  " + m[1];
  modeSel.appendChild(o);
});
var patSel = document.getElementById("pattern");
(D.pattern_info || []).forEach(function (p, k) {
  var o = document.createElement("option"); o.value = k; o.textContent = p.label;
  patSel.appendChild(o);
});

var STEPS = [];
[5000, 10000, 25000, 50000, 100000, 150000, 250000, 500000, 1000000, 2000000, 5000000]
  .forEach(function (s) { if (s < N) STEPS.push(s); });
if (STEPS.indexOf(D.budget) < 0) STEPS.push(D.budget);
STEPS.push(N);
STEPS = STEPS.filter(function (v, k, a) { return a.indexOf(v) === k; }).sort(function (a, b) { return a - b; });
var budgetIn = document.getElementById("budget");
budgetIn.max = STEPS.length - 1; budgetIn.value = STEPS.indexOf(D.budget);
var sizeIn = document.getElementById("size");
sizeIn.value = state.size;

function updateBudgetText() {
  var drawn = shownIdx ? shownIdx.length : state.shown;
  document.getElementById("budget-val").textContent = fmt(drawn);
  document.getElementById("size-val").textContent = state.size + " px";
  document.getElementById("clip-val").textContent = state.clip + " %";
  document.getElementById("budget-note").textContent =
    "Point budget: drawing " + fmt(drawn) + " of " + fmt(N) + " embedded points" +
    (D.n_points > N ? " (" + fmt(D.n_points) + " in the scene; the file embeds a uniform " +
      "sample of " + fmt(D.max_points) + ")" : "") +
    ". Points are stored in a seeded random order (seed " + D.seed + "), so any count is a " +
    "uniform sample; the page opens with " + fmt(D.budget) + " so that it stays responsive " +
    "without a GPU. Raise 'points shown' for detail.";
}

function legendEntry(k, name, value, mode, present) {
  var off = state.hidden[mode] && state.hidden[mode][k];
  return "<div class='entry" + (off ? " off" : "") + (present ? "" : " absent") +
    "' data-k='" + k + "'><span class='sw' style='background:" + labelColour(k) +
    "'></span><span class='nm'>" + esc(name) + "</span><span class='val'>" + value + "</span></div>";
}
function counts(lab) {
  var c = {};
  for (var i = 0; i < N; i++) c[lab[i]] = (c[lab[i]] || 0) + 1;
  return c;
}
var countCache = {};
function renderLegend() {
  var el = document.getElementById("legend"), title = document.getElementById("legend-title");
  var m = state.mode, h = "";
  document.getElementById("pattern-row").style.display = m === "patterns" ? "" : "none";
  if (m === "prediction" || m === "ground_truth") {
    var names = labelNames(m), cnt = countCache[m] || (countCache[m] = counts(LAB[m]));
    var iou = D.class_iou;
    title.textContent = m === "prediction" ? "Legend: predicted class" : "Legend: true class";
    if (iou) h += "<p class='note'>IoU of the prediction per class (clusters matched to " +
      "classes by the Hungarian method on this scene)" + "</p>";
    else if (m === "prediction") h += "<p class='note'>No ground truth: ids are clusters, not classes.</p>";
    names.forEach(function (nm, k) {
      var v = iou && k < D.class_names.length ? pct(iou[D.class_names[k]]) :
        pct((cnt[k] || 0) / N);
      h += legendEntry(k, nm, v, m, (cnt[k] || 0) > 0);
    });
    if (cnt[-1]) h += legendEntry(-1, m === "prediction" ? "no prediction" : "unlabelled",
                                  pct(cnt[-1] / N), m, true);
  } else if (m === "superpoints") {
    title.textContent = "Legend: superpoints";
    h += "<p class='note'>" + fmt(D.n_superpoints) + " superpoints, one colour each (colours " +
      "repeat); grey: no superpoint.</p>";
  } else if (m === "patterns") {
    var p = D.pattern_info[state.pattern], s = patternScale(state.pattern);
    title.textContent = "Legend: global pattern";
    h += "<p class='note'>" + (p.rank ? "Pattern ranked " + p.rank + " by feature energy" +
      (p.n_fitted ? " of the " + p.n_fitted + " fitted" : "") : esc(p.label)) +
      (p.eigenvalue !== undefined ? ": graph frequency " + p.eigenvalue.toPrecision(4) : "") +
      (p.energy !== undefined ? ", " + pct(p.energy) + " of the energy" : "") +
      ". Each superpoint is coloured by its value in this eigenvector of the superpoint " +
      "graph's Laplacian (blue negative, red positive; an eigenvector's sign is arbitrary); " +
      "grey: no superpoint. Keys [ and ] step through the patterns.</p>";
    var g = [];
    for (var q = 0; q <= 10; q++) g.push(rgbStr(diverging(-1 + q / 5)) + " " + (q * 10) + "%");
    h += "<div class='bar' style='background:linear-gradient(to right," + g.join(",") + ")'></div>";
    h += "<div class='ticks'><span>" + (-s).toPrecision(3) + "</span><span>0</span><span>" +
      s.toPrecision(3) + "</span></div>";
  } else if (m === "rgb") {
    title.textContent = "Legend: RGB";
    h += "<p class='note'>The colour of each point as scanned.</p>";
  } else {
    title.textContent = "Legend: height";
    var g2 = [];
    for (var q2 = 0; q2 <= 4; q2++) g2.push(rgbStr(sequential(q2 / 4)) + " " + (q2 * 25) + "%");
    h += "<div class='bar' style='background:linear-gradient(to right," + g2.join(",") + ")'></div>" +
      "<div class='ticks'><span>low</span><span>high z</span></div>";
  }
  el.innerHTML = h;
}
document.getElementById("legend").addEventListener("click", function (ev) {
  var e = ev.target.closest(".entry");
  if (!e || !state.hidden[state.mode]) return;
  var k = +e.getAttribute("data-k"), h = state.hidden[state.mode];
  if (h[k]) delete h[k]; else h[k] = true;
  renderLegend(); draw();
});

function showInfo(i) {
  var el = document.getElementById("info");
  if (i < 0) { el.textContent = "Click a point to see its class, superpoint and coordinates."; return; }
  var c = D.centre, rows = [];
  rows.push(["point", "#" + fmt(ORDER[i]) + " of the scene"]);
  rows.push(["x, y, z", [X[i] + c[0], Y[i] + c[1], Z[i] + c[2]].map(function (v) { return v.toFixed(3); }).join(", ") + " m"]);
  if (RGB) rows.push(["rgb", RGB[3 * i] + ", " + RGB[3 * i + 1] + ", " + RGB[3 * i + 2]]);
  ["prediction", "ground_truth"].forEach(function (m) {
    if (!LAB[m]) return;
    var k = LAB[m][i];
    rows.push([m === "prediction" ? "predicted" : "true class", k < 0 ?
      (m === "prediction" ? "none" : "unlabelled") :
      "<span class='sw' style='display:inline-block;width:10px;height:10px;background:" +
      labelColour(k) + "'></span> " + esc(labelNames(m)[k])]);
  });
  if (SP) {
    var s = SP[i];
    rows.push(["superpoint", s < 0 ? "none" : String(s)]);
    if (PAT && s >= 0) rows.push(["pattern value", PAT[s * NPAT + state.pattern].toPrecision(4) +
      " (" + esc(D.pattern_info[state.pattern].label) + ")"]);
  }
  el.innerHTML = "<table>" + rows.map(function (r) {
    return "<tr><td>" + r[0] + "</td><td>" + r[1] + "</td></tr>"; }).join("") + "</table>";
}
function select(i) {
  state.selected = i; showInfo(i);
  drawing = drawing.then(function () {
    var t = selTrace();
    return Plotly.restyle(gd, {x: [t.x], y: [t.y], z: [t.z]}, [1]);
  });
  return drawing;
}
viewer.select = select;

function setMode(m) {
  if (!D.modes.some(function (x) { return x[0] === m; })) return drawing;
  state.mode = m; modeSel.value = m; renderLegend(); showInfo(state.selected);
  return draw();
}
function setPattern(k) {
  if (!NPAT) return drawing;
  state.pattern = (k + NPAT) % NPAT; patSel.value = state.pattern;
  if (state.mode === "patterns") { renderLegend(); showInfo(state.selected); return draw(); }
  return drawing;
}
viewer.setMode = setMode; viewer.setPattern = setPattern;
function setCamera(cam) {
  cam.projection = {type: state.ortho ? "orthographic" : "perspective"};
  return relayout({"scene.camera": cam});
}
function resetView() { return setCamera(JSON.parse(JSON.stringify(HOME))); }
function topView() { return setCamera({eye: {x: 0, y: -0.001, z: 2.2}, up: {x: 0, y: 1, z: 0}, center: {x: 0, y: 0, z: 0}}); }
function frontView() { return setCamera({eye: {x: 0, y: -2.2, z: 0.35}, up: {x: 0, y: 0, z: 1}, center: {x: 0, y: 0, z: 0}}); }
viewer.resetView = resetView;
function toggle(id, on) { document.getElementById(id).classList.toggle("on", on); }
function setBackground(dark) {
  state.dark = dark; document.body.className = dark ? "dark" : "light"; toggle("background", !dark);
  var bg = dark ? "#1b1d21" : "#ffffff", a = axis(state.axes);
  return relayout({paper_bgcolor: bg, plot_bgcolor: bg, "scene.bgcolor": bg,
                   "scene.xaxis": a, "scene.yaxis": a, "scene.zaxis": a});
}
function setAxes(on) {
  state.axes = on; toggle("axes", on);
  var a = axis(on);
  return relayout({"scene.xaxis": a, "scene.yaxis": a, "scene.zaxis": a});
}
function setOrtho(on) {
  state.ortho = on; toggle("ortho", on);
  return relayout({"scene.camera.projection.type": on ? "orthographic" : "perspective"});
}
function setSize(s) {
  state.size = Math.max(1, Math.min(12, s)); sizeIn.value = state.size;
  updateBudgetText();
  drawing = drawing.then(function () {
    return Plotly.restyle(gd, {"marker.size": [state.size, Math.max(8, 3 * state.size)]}, [0, 1]);
  });
  return drawing;
}
viewer.setSize = setSize;
function setShown(n) { state.shown = n; return draw(); }
function setClip(c) { state.clip = Math.max(0, Math.min(100, c)); document.getElementById("clip").value = state.clip; return draw(); }
viewer.setClip = setClip;
viewer.setShown = setShown;

modeSel.addEventListener("change", function () { setMode(modeSel.value); });
patSel.addEventListener("change", function () { setPattern(+patSel.value); });
sizeIn.addEventListener("change", function () { setSize(+sizeIn.value); });
budgetIn.addEventListener("input", function () {
  document.getElementById("budget-val").textContent = fmt(STEPS[+budgetIn.value]); });
budgetIn.addEventListener("change", function () { setShown(STEPS[+budgetIn.value]); });
document.getElementById("clip").addEventListener("change", function (ev) { setClip(+ev.target.value); });
document.getElementById("reset").addEventListener("click", resetView);
document.getElementById("view-top").addEventListener("click", topView);
document.getElementById("view-front").addEventListener("click", frontView);
document.getElementById("ortho").addEventListener("click", function () { setOrtho(!state.ortho); });
document.getElementById("axes").addEventListener("click", function () { setAxes(!state.axes); });
document.getElementById("background").addEventListener("click", function () { setBackground(!state.dark); });
document.getElementById("drag").addEventListener("change", function (ev) {
  relayout({"scene.dragmode": ev.target.value}); });
document.addEventListener("keydown", function (ev) {
  if (ev.target.tagName === "INPUT" || ev.target.tagName === "SELECT" || ev.ctrlKey || ev.metaKey) return;
  var k = ev.key;
  if (k >= "1" && k <= "9" && +k <= D.modes.length) setMode(D.modes[+k - 1][0]);
  else if (k === "+" || k === "=") setSize(state.size + 0.5);
  else if (k === "-") setSize(state.size - 0.5);
  else if (k === "]") setPattern(state.pattern + 1);
  else if (k === "[") setPattern(state.pattern - 1);
  else if (k === "r" || k === "R") resetView();
  else if (k === "t" || k === "T") topView();
  else if (k === "f" || k === "F") frontView();
  else if (k === "o" || k === "O") setOrtho(!state.ortho);
  else if (k === "a" || k === "A") setAxes(!state.axes);
  else if (k === "b" || k === "B") setBackground(!state.dark);
  else return;
  ev.preventDefault();
});

renderLegend();
draw().then(function () {
  // plotly's 3D scene reports "click" on every frame drawn while a button is held over a
  // point (and a selection redraws): so a point is selected once, on a button release that
  // did not drag, from the last point reported under the cursor.
  var press = null, under = -1;
  function pointOf(ev) {
    var p = (ev.points || []).filter(function (q) { return q.curveNumber === 0; })[0];
    return p ? (shownIdx ? shownIdx[p.pointNumber] : p.pointNumber) : -1;
  }
  gd.on("plotly_hover", function (ev) { under = pointOf(ev); });
  gd.on("plotly_unhover", function () { under = -1; });
  gd.on("plotly_click", function (ev) { var i = pointOf(ev); if (i >= 0) under = i; });
  gd.addEventListener("mousedown", function (ev) {
    press = {x: ev.clientX, y: ev.clientY};
  }, true);
  window.addEventListener("mouseup", function (ev) {
    if (!press) return;
    var moved = Math.abs(ev.clientX - press.x) + Math.abs(ev.clientY - press.y);
    press = null;
    if (moved < 6 && under >= 0 && under !== state.selected) select(under);
  }, true);
  gd.on("plotly_doubleclick", function () { resetView(); return false; });
  document.getElementById("loading").style.display = "none";
  viewer.timings.first_draw_ms = performance.now() - T0;
  requestAnimationFrame(function () { requestAnimationFrame(function () {
    viewer.timings.first_frame_ms = performance.now() - T0;
    viewer.timings.first_frame_since_navigation_ms = performance.now();
    viewer.ready = true;
    document.body.setAttribute("data-ready", "1");
  }); });
}).catch(function (err) {
  viewer.error = String(err && err.message || err);
  document.getElementById("loading").textContent = "Could not draw the points: " + viewer.error +
    " (this page needs WebGL).";
});
})();
"""


def render_plotly_view(view, *, budget: int, max_points: int = 1_000_000, seed: int = 0,
                       point_size: float = 2.0) -> str:
    """The plotly page of ``view`` as one HTML string (plotly.js inlined).

    Parameters
    ----------
    view : ViewData
    budget : int
        Points drawn when the page opens.
    max_points : int, default=1_000_000
        Points embedded.
    seed : int, default=0
        Seeds the point order.
    point_size : float, default=2.0
        Marker size in pixels.

    Returns
    -------
    html : str
    """
    from plotly.offline import get_plotlyjs

    from logosp.viewer.page import _check_counts, _escape, _json_for_html, _payload

    _check_counts(budget, max_points, point_size)
    data = _payload(view, int(budget), int(max_points), int(seed), float(point_size))
    parts = {"TITLE": _escape(f"{view.name} - logosp view (plotly)"), "CSS": PAGE_CSS,
             "DATA": _json_for_html(data),
             "PLOTLYJS": get_plotlyjs().replace("</script", "<\\/script"), "APPJS": PAGE_JS}
    return re.sub(r"@@([A-Z]+)@@", lambda m: parts[m.group(1)], PAGE_TEMPLATE)
