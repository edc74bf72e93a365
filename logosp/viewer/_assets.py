"""The page's markup, style and controller script: a WebGL2 point renderer of our own.

Kept as Python strings so that the package needs no data files and the page no library. The
controller decodes the embedded arrays, uploads the positions to the GPU once, and keeps one
RGBA colour buffer per colour mode (built on first use, then cached on the GPU), so that a
mode switch binds another buffer instead of rebuilding geometry. Points are ``gl.POINTS``
squares; hidden classes (alpha 0) and the height clip are dropped in the vertex shader.

Level of detail: the points are stored in a seeded random order, so any prefix is a uniform
sample. While the camera moves only an adaptive prefix is drawn (sized from the measured
time of the last frame); when it stops, every point of the budget is drawn again. Picking
projects the drawn points in JS and keeps the front-most whose drawn square covers the
cursor, so the reported point is the one seen there (another GPU pass over a million points
would take seconds with software WebGL).
"""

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
    <div id="plot"><canvas id="gl"></canvas><div id="axis-labels"></div></div>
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
    <div class="row"><label for="lod">While moving</label>
      <select id="lod"><option value="auto">fewer points (LOD, auto)</option>
      <option value="100000">100,000 points</option><option value="25000">25,000 points</option>
      <option value="off">every point</option></select></div>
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
      <button id="png" title="P">Save PNG</button>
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
      pattern, R reset view, T top, F front, O orthographic, A axes, B background, P save PNG.
      Click a legend entry to hide or show that class; 'clip above' hides
      points above a height (the ceiling of a room).</p></details>
  </aside>
</div>
<script type="application/json" id="logosp-data">@@DATA@@</script>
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
#plot { position: absolute; inset: 0; overflow: hidden; }
#gl { position: absolute; inset: 0; width: 100%; height: 100%; display: block;
  touch-action: none; }
#axis-labels { position: absolute; inset: 0; pointer-events: none; }
#axis-labels span { position: absolute; font-size: 11px; transform: translate(4px, -50%);
  white-space: nowrap; }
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
var T0 = performance.now();
var D = JSON.parse(document.getElementById("logosp-data").textContent);
var viewer = window.logospViewer = {ready: false, timings: {}, error: null, data: D,
                                    drawn: 0, selected: -1, frame: {count: 0, moving: false},
                                    lastMovingFrame: null};
function fail(err) {
  viewer.error = String(err && err.message || err);
  document.getElementById("loading").textContent = "Could not draw the points: " +
    viewer.error + " (this page needs WebGL 2).";
}

// Base64 straight into typed arrays: one pass, no intermediate binary string (atob's copy
// of a million points' arrays is tens of megabytes).
var B64 = new Uint8Array(128);
"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/".split("")
  .forEach(function (c, k) { B64[c.charCodeAt(0)] = k; });
function dec(s, T) {
  var n = s.length, pad = n && s[n - 1] === "=" ? (s[n - 2] === "=" ? 2 : 1) : 0;
  var m = n / 4 * 3 - pad, out = new Uint8Array(m), j = 0, i = 0;
  for (; i + 4 <= n && j + 3 <= m; i += 4) {
    var v = (B64[s.charCodeAt(i)] << 18) | (B64[s.charCodeAt(i + 1)] << 12) |
      (B64[s.charCodeAt(i + 2)] << 6) | B64[s.charCodeAt(i + 3)];
    out[j++] = v >> 16; out[j++] = (v >> 8) & 255; out[j++] = v & 255;
  }
  if (j < m) {
    var w = (B64[s.charCodeAt(i)] << 18) | (B64[s.charCodeAt(i + 1)] << 12) |
      (B64[s.charCodeAt(i + 2)] << 6) | B64[s.charCodeAt(i + 3)];
    out[j++] = w >> 16; if (j < m) out[j++] = (w >> 8) & 255;
  }
  return new T(out.buffer);
}
function intArray(key) {
  return D[key] ? dec(D[key], D[key + "_dtype"] === "int32" ? Int32Array : Int16Array) : null;
}
var N = D.n_embedded;
var XYZ = dec(D.xyz, Float32Array);
var ORDER = dec(D.order, Int32Array);
var RGB = D.rgb ? dec(D.rgb, Uint8Array) : null;
var LAB = {prediction: intArray("prediction"), ground_truth: intArray("ground_truth")};
var SP = D.superpoints ? dec(D.superpoints, Int32Array) : null;
var SP_PAL = D.sp_palette ? dec(D.sp_palette, Uint8Array) : null;
var PAT = D.patterns ? dec(D.patterns, Float32Array) : null;
var NPAT = D.n_patterns || 0;
var PAL = D.palette;
var NONE = [110, 110, 110];
var ZLO = Infinity, ZHI = -Infinity;
for (var zi = 2; zi < 3 * N; zi += 3) { var zv = XYZ[zi]; if (zv < ZLO) ZLO = zv; if (zv > ZHI) ZHI = zv; }
if (!N) { ZLO = 0; ZHI = 0; }
viewer.timings.decode_ms = performance.now() - T0;

var state = {mode: D.modes[0][0], pattern: 0, size: D.point_size, shown: D.budget,
             hidden: {prediction: {}, ground_truth: {}}, dark: true, axes: false,
             ortho: false, selected: -1, clip: 100, lod: "auto", drag: "turntable"};

function fmt(n) { return n.toLocaleString("en-US"); }
function pct(v) { return v === null || v === undefined ? "-" : (100 * v).toFixed(1) + " %"; }
function rgbStr(c) { return "rgb(" + c[0] + "," + c[1] + "," + c[2] + ")"; }
function esc(s) {
  return String(s).replace(/[&<>"]/g, function (c) {
    return {"&": "&amp;", "<": "&lt;", ">": "&gt;", "\"": "&quot;"}[c]; });
}
function labelNames(mode) { return mode === "prediction" ? D.prediction_names : D.class_names; }
function labelRGB(k) { return k < 0 ? NONE : PAL[k % PAL.length]; }
function labelColour(k) { return rgbStr(labelRGB(k)); }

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

// RGBA colours of every embedded point in a mode; alpha 0 marks a class hidden in the legend.
function colourArray(mode, k) {
  var c = new Uint8Array(4 * N), i, v, e;
  function byTable(ids, lut, n) {     // lut: n RGB triples; ids < 0 are grey
    for (i = 0; i < N; i++) {
      v = ids[i];
      if (v < 0) { c[4 * i] = NONE[0]; c[4 * i + 1] = NONE[1]; c[4 * i + 2] = NONE[2]; }
      else { e = 3 * (v % n); c[4 * i] = lut[e]; c[4 * i + 1] = lut[e + 1]; c[4 * i + 2] = lut[e + 2]; }
      c[4 * i + 3] = 255;
    }
  }
  if (mode === "rgb") {
    for (i = 0; i < N; i++) {
      c[4 * i] = RGB[3 * i]; c[4 * i + 1] = RGB[3 * i + 1]; c[4 * i + 2] = RGB[3 * i + 2];
      c[4 * i + 3] = 255;
    }
  } else if (mode === "prediction" || mode === "ground_truth") {
    var flat = new Uint8Array(3 * PAL.length);
    PAL.forEach(function (p, q) { flat[3 * q] = p[0]; flat[3 * q + 1] = p[1]; flat[3 * q + 2] = p[2]; });
    var lab = LAB[mode], h = state.hidden[mode];
    byTable(lab, flat, PAL.length);
    if (Object.keys(h).length)
      for (i = 0; i < N; i++) if (h[lab[i]]) c[4 * i + 3] = 0;
  } else if (mode === "superpoints") {
    byTable(SP, SP_PAL, SP_PAL.length / 3);
  } else if (mode === "patterns") {
    var scale = patternScale(k), nsp = PAT.length / NPAT, lutp = new Uint8Array(3 * nsp);
    for (var s = 0; s < nsp; s++) {
      var d = diverging(PAT[s * NPAT + k] / scale);
      lutp[3 * s] = d[0]; lutp[3 * s + 1] = d[1]; lutp[3 * s + 2] = d[2];
    }
    byTable(SP, lutp, nsp);
  } else {
    var luth = new Uint8Array(3 * 64), span = Math.max(ZHI - ZLO, 1e-9);
    for (var q = 0; q < 64; q++) { var t = sequential(q / 63); luth.set(t, 3 * q); }
    for (i = 0; i < N; i++) {
      e = 3 * Math.round(63 * (XYZ[3 * i + 2] - ZLO) / span);
      c[4 * i] = luth[e]; c[4 * i + 1] = luth[e + 1]; c[4 * i + 2] = luth[e + 2]; c[4 * i + 3] = 255;
    }
  }
  return c;
}

// ------------------------------------------------------------------------- WebGL
var canvas = document.getElementById("gl");
var gl = canvas.getContext("webgl2", {antialias: false, alpha: false, depth: true,
                                      preserveDrawingBuffer: false});
if (!gl) { fail("WebGL 2 is not available in this browser"); return; }

function compile(vs, fs) {
  function sh(type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src); gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }
  var p = gl.createProgram();
  gl.attachShader(p, sh(gl.VERTEX_SHADER, vs)); gl.attachShader(p, sh(gl.FRAGMENT_SHADER, fs));
  gl.bindAttribLocation(p, 0, "a_pos"); gl.bindAttribLocation(p, 1, "a_col");
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
  var u = {}, n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (var k = 0; k < n; k++) { var a = gl.getActiveUniform(p, k); u[a.name] = gl.getUniformLocation(p, a.name); }
  return {p: p, u: u};
}
// Hidden (alpha 0) and clipped points leave the clip volume in the vertex shader, so that
// no fragment work is spent on them and no geometry is rebuilt when a class is toggled.
var POINT_VS = "#version 300 es\n" +
  "layout(location=0) in vec3 a_pos; layout(location=1) in vec4 a_col;\n" +
  "uniform mat4 u_mvp; uniform float u_size; uniform float u_zmax;\n" +
  "out vec3 v_col;\n" +
  "void main() {\n" +
  "  if (a_col.a < 0.5 || a_pos.z > u_zmax) { gl_Position = vec4(2.0, 2.0, 2.0, 1.0); gl_PointSize = 1.0; return; }\n" +
  "  gl_Position = u_mvp * vec4(a_pos, 1.0); gl_PointSize = u_size; v_col = a_col.rgb;\n" +
  "}\n";
var POINT_FS = "#version 300 es\nprecision mediump float;\nin vec3 v_col; out vec4 o;\n" +
  "void main() { o = vec4(v_col, 1.0); }\n";
var MARK_VS = "#version 300 es\nuniform mat4 u_mvp; uniform vec3 u_p; uniform float u_size;\n" +
  "void main() { gl_Position = u_mvp * vec4(u_p, 1.0); gl_PointSize = u_size; }\n";
var MARK_FS = "#version 300 es\nprecision mediump float;\nout vec4 o;\n" +
  "void main() { float r = length(gl_PointCoord - 0.5) * 2.0;\n" +
  "  if (r > 1.0 || r < 0.62) discard; o = vec4(1.0, 0.17, 0.84, 1.0); }\n";
var LINE_VS = "#version 300 es\nlayout(location=0) in vec3 a_pos; layout(location=1) in vec4 a_col;\n" +
  "uniform mat4 u_mvp; out vec3 v_col;\n" +
  "void main() { gl_Position = u_mvp * vec4(a_pos, 1.0); v_col = a_col.rgb; }\n";
var LINE_FS = "#version 300 es\nprecision mediump float;\nin vec3 v_col; out vec4 o;\n" +
  "void main() { o = vec4(v_col, 1.0); }\n";
var progPoint, progMark, progLine;
try {
  progPoint = compile(POINT_VS, POINT_FS);
  progMark = compile(MARK_VS, MARK_FS); progLine = compile(LINE_VS, LINE_FS);
} catch (err) { fail(err); return; }
var SIZE_RANGE = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE);

var vao = gl.createVertexArray();
gl.bindVertexArray(vao);
var posBuf = gl.createBuffer();
gl.bindBuffer(gl.ARRAY_BUFFER, posBuf);
gl.bufferData(gl.ARRAY_BUFFER, XYZ, gl.STATIC_DRAW);
gl.enableVertexAttribArray(0);
gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
gl.enableVertexAttribArray(1);

// One GPU buffer per colour mode (and pattern), built on first use: switching binds it.
var colourBufs = {};
function modeKey(mode, k) { return mode === "patterns" ? "patterns:" + k : mode; }
function colourBuffer(mode, k, rebuild) {
  var key = modeKey(mode, k), b = colourBufs[key];
  if (b && !rebuild) return b;
  var t = performance.now(), c = colourArray(mode, k);
  if (!b) b = colourBufs[key] = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, b);
  gl.bufferData(gl.ARRAY_BUFFER, c, gl.STATIC_DRAW);
  viewer.timings["colours_" + key + "_ms"] = performance.now() - t;
  return b;
}
function bindColours() {
  gl.bindVertexArray(vao);
  gl.bindBuffer(gl.ARRAY_BUFFER, colourBuffer(state.mode, state.pattern, false));
  gl.vertexAttribPointer(1, 4, gl.UNSIGNED_BYTE, true, 0, 0);
}

// Axes: the scene's bounding box (grey) and x / y / z from its low corner (red/green/blue).
var ext = D.extent, H = [ext[0] / 2, ext[1] / 2, ext[2] / 2];
var lineVao = gl.createVertexArray(), lineCount = 0;
(function () {
  var v = [], c = [], k, g = [0.45, 0.47, 0.52];
  var corner = function (m) { return [(m & 1 ? 1 : -1) * H[0], (m & 2 ? 1 : -1) * H[1], (m & 4 ? 1 : -1) * H[2]]; };
  for (var a = 0; a < 8; a++) for (k = 0; k < 3; k++) {
    var b = a | (1 << k);
    if (b !== a) { v.push.apply(v, corner(a)); v.push.apply(v, corner(b)); c.push.apply(c, g); c.push.apply(c, g); }
  }
  var cols = [[0.9, 0.25, 0.25], [0.3, 0.85, 0.3], [0.35, 0.55, 1.0]];
  for (k = 0; k < 3; k++) {
    var e = [-H[0], -H[1], -H[2]];
    v.push.apply(v, e); e[k] += 2 * H[k] * 1.15; v.push.apply(v, e);
    c.push.apply(c, cols[k]); c.push.apply(c, cols[k]);
  }
  lineCount = v.length / 3;
  gl.bindVertexArray(lineVao);
  var pb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, pb);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(v), gl.STATIC_DRAW);
  gl.enableVertexAttribArray(0); gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
  var cb = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, cb);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(c.map(function (x) { return x; })), gl.STATIC_DRAW);
  gl.enableVertexAttribArray(1); gl.vertexAttribPointer(1, 3, gl.FLOAT, false, 0, 0);
  gl.bindVertexArray(null);
})();
var markVao = gl.createVertexArray();

// ------------------------------------------------------------------------- camera
// The camera is a target, a distance and an orthonormal frame (right, up, back: back points
// from the target to the eye). Turntable turns the frame about world z and its own right
// axis (so z stays up); orbit turns it about its own up and right axes (free).
var FOVY = 45 * Math.PI / 180, TANH = Math.tan(FOVY / 2);
var RADIUS = Math.max(0.5 * Math.hypot(ext[0], ext[1], ext[2]), 1e-6);
function norm(v) { var l = Math.hypot(v[0], v[1], v[2]) || 1; return [v[0] / l, v[1] / l, v[2] / l]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function rot(v, ax, t) {   // Rodrigues: v turned by t radians about the unit axis ax
  var c = Math.cos(t), s = Math.sin(t), k = cross(ax, v), d = dot(ax, v) * (1 - c);
  return [v[0] * c + k[0] * s + ax[0] * d, v[1] * c + k[1] * s + ax[1] * d, v[2] * c + k[2] * s + ax[2] * d];
}
function frame(back, up) {
  var b = norm(back), r = norm(cross(up, b));
  return {r: r, u: cross(b, r), b: b};
}
var cam;
function setView(back, up) {
  var f = frame(back, up);
  cam = {target: [0, 0, 0], dist: 1.1 * RADIUS / Math.sin(FOVY / 2), r: f.r, u: f.u, b: f.b};
}
function homeView() { setView([-1.15, -1.45, 1.05], [0, 0, 1]); }
homeView();
function matrices(w, h) {
  var e = [cam.target[0] + cam.b[0] * cam.dist, cam.target[1] + cam.b[1] * cam.dist,
           cam.target[2] + cam.b[2] * cam.dist];
  var r = cam.r, u = cam.u, b = cam.b;
  var V = [r[0], u[0], b[0], 0, r[1], u[1], b[1], 0, r[2], u[2], b[2], 0,
           -dot(r, e), -dot(u, e), -dot(b, e), 1];
  var aspect = w / Math.max(h, 1), far = cam.dist + 2 * RADIUS, P = new Array(16).fill(0);
  if (state.ortho) {
    var hh = cam.dist * TANH, near = cam.dist - 2 * RADIUS;
    P[0] = 1 / (hh * aspect); P[5] = 1 / hh; P[10] = -2 / (far - near);
    P[14] = -(far + near) / (far - near); P[15] = 1;
  } else {
    var n = Math.max(cam.dist - 2 * RADIUS, cam.dist * 1e-3), f = 1 / TANH;
    P[0] = f / aspect; P[5] = f; P[10] = (far + n) / (n - far); P[11] = -1;
    P[14] = 2 * far * n / (n - far);
  }
  var M = new Float32Array(16);
  for (var c = 0; c < 4; c++) for (var q = 0; q < 4; q++) {
    var s = 0;
    for (var k = 0; k < 4; k++) s += P[k * 4 + q] * V[c * 4 + k];
    M[c * 4 + q] = s;
  }
  return M;
}
function turn(dx, dy) {
  var k = 0.008, t = -dx * k, p = -dy * k, z = [0, 0, 1];
  var axis = state.drag === "orbit" ? cam.u : z;
  cam.r = rot(cam.r, axis, t); cam.u = rot(cam.u, axis, t); cam.b = rot(cam.b, axis, t);
  var b2 = rot(cam.b, cam.r, p);
  if (state.drag === "orbit" || Math.abs(b2[2]) < 0.999) { cam.u = rot(cam.u, cam.r, p); cam.b = b2; }
  // Re-orthonormalise: many small turns drift.
  var f = frame(cam.b, cam.u); cam.r = f.r; cam.u = f.u; cam.b = f.b;
}
function pan(dx, dy) {
  var s = 2 * cam.dist * TANH / Math.max(canvas.clientHeight, 1);
  for (var j = 0; j < 3; j++) cam.target[j] += (-dx * cam.r[j] + dy * cam.u[j]) * s;
}
function zoom(f) { cam.dist = Math.max(RADIUS * 1e-3, Math.min(RADIUS * 100, cam.dist * f)); }

// ------------------------------------------------------------------------- drawing
var count = 0;          // points drawn at rest: the budget, in the stored (random) order
var lodCount = Math.min(D.budget, 250000);
var moving = false, movedAt = 0, frameQueued = false;
function resize() {
  var dpr = window.devicePixelRatio || 1;
  var w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}
function zmax() { return state.clip >= 100 ? Infinity : ZLO + (ZHI - ZLO) * state.clip / 100; }
function pointSize() {
  var dpr = window.devicePixelRatio || 1;
  return Math.max(SIZE_RANGE[0], Math.min(SIZE_RANGE[1], state.size * dpr));
}
function render(n) {
  resize();
  var M = matrices(canvas.width, canvas.height);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.viewport(0, 0, canvas.width, canvas.height);
  var bg = state.dark ? [0x1b, 0x1d, 0x21] : [255, 255, 255];
  gl.clearColor(bg[0] / 255, bg[1] / 255, bg[2] / 255, 1);
  gl.enable(gl.DEPTH_TEST);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  gl.useProgram(progPoint.p);
  gl.uniformMatrix4fv(progPoint.u.u_mvp, false, M);
  gl.uniform1f(progPoint.u.u_size, pointSize());
  gl.uniform1f(progPoint.u.u_zmax, Math.min(zmax(), 3.4e38));
  bindColours();
  gl.drawArrays(gl.POINTS, 0, n);
  if (state.axes) {
    gl.useProgram(progLine.p);
    gl.uniformMatrix4fv(progLine.u.u_mvp, false, M);
    gl.bindVertexArray(lineVao);
    gl.drawArrays(gl.LINES, 0, lineCount);
  }
  if (state.selected >= 0) {
    var i = state.selected;
    gl.disable(gl.DEPTH_TEST);
    gl.useProgram(progMark.p);
    gl.uniformMatrix4fv(progMark.u.u_mvp, false, M);
    gl.uniform3f(progMark.u.u_p, XYZ[3 * i], XYZ[3 * i + 1], XYZ[3 * i + 2]);
    gl.uniform1f(progMark.u.u_size, Math.min(SIZE_RANGE[1], Math.max(14, 3 * pointSize())));
    gl.bindVertexArray(markVao);
    gl.drawArrays(gl.POINTS, 0, 1);
  }
  gl.bindVertexArray(null);
  viewer.frame = {count: n, moving: moving};
  if (moving) viewer.lastMovingFrame = {count: n, at: performance.now()};
  placeAxisLabels(M);
}
// SwiftShader (and GPUs) run the commands asynchronously: reading one pixel back waits for
// the frame, so that the timings below include the drawing itself.
var px = new Uint8Array(4);
function finish() { gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px); }

function adapt(dt) {
  // The next moving frame's prefix from the last one's interval dt (ms): about 25 frames a
  // second, halving at most per frame, never below 10,000 points (a scene still reads).
  if (dt > 2000) return;
  if (dt > 50) lodCount = Math.max(10000, Math.round(lodCount * Math.max(0.5, 40 / dt)));
  else if (dt < 30) lodCount = Math.round(lodCount * 1.2);
}
function frameNow() {
  frameQueued = false;
  var now = performance.now();
  if (moving && now - movedAt > 160) moving = false;
  if (moving && state.lod !== "off") {
    // Aim at about 25 frames a second: the time the last moving frame took, to its last
    // pixel (the intervals between frames also hold the waits for the mouse), says how many
    // points the next can draw. A prefix of the random order is a uniform sample.
    if (typeof state.lod === "number") lodCount = state.lod;
    lodCount = Math.max(1, Math.min(lodCount, count));
    render(Math.min(count, lodCount)); finish();
    if (state.lod === "auto") adapt(performance.now() - now);
  } else {
    render(count);
  }
  if (moving) { setTimeout(request, 170); }
}
function request() { if (!frameQueued) { frameQueued = true; requestAnimationFrame(frameNow); } }
function moved() { moving = true; movedAt = performance.now(); request(); }

// A full-detail frame, finished: what the controls below return (as a promise).
function redraw() {
  var t = performance.now();
  moving = false; render(count); finish();
  viewer.timings.last_draw_ms = performance.now() - t;
  return Promise.resolve();
}
function recount() {
  // The points drawn at rest: the budget less hidden classes and the clip.
  var h = LAB[state.mode] ? state.hidden[state.mode] : null, z = zmax(), n = 0, lab = LAB[state.mode];
  if (h && !Object.keys(h).length) h = null;
  if (!h && z === Infinity) n = count;
  else for (var i = 0; i < count; i++) { if (h && h[lab[i]]) continue; if (XYZ[3 * i + 2] > z) continue; n++; }
  viewer.drawn = n;
  updateBudgetText();
}

// ------------------------------------------------------------------------- picking
function pickAt(cx, cy) {
  // The front-most drawn point under client pixel (cx, cy) of the canvas, else the drawn
  // point nearest to it within 4 px, or -1. Every drawn point is projected here in JS (about
  // 10 ms a million points): the hit test of the squares the GPU draws, depth included, at
  // a fraction of the cost of another pass of the points through software WebGL.
  resize();
  var W = canvas.width, HH = canvas.height, dpr = W / Math.max(canvas.clientWidth, 1);
  var M = matrices(W, HH), px = Math.floor(cx * dpr) + 0.5, py = Math.floor(cy * dpr) + 0.5;
  var half = pointSize() / 2, lim = half + 4 * dpr, z = zmax(), lab = LAB[state.mode];
  var h = lab ? state.hidden[state.mode] : null;
  if (h && !Object.keys(h).length) h = null;
  var m0 = M[0], m1 = M[1], m2 = M[2], m3 = M[3], m4 = M[4], m5 = M[5], m6 = M[6], m7 = M[7],
      m8 = M[8], m9 = M[9], m10 = M[10], m11 = M[11], m12 = M[12], m13 = M[13], m14 = M[14],
      m15 = M[15];
  var best = -1, bestD = Infinity, bestZ = Infinity;
  for (var i = 0; i < count; i++) {
    var x = XYZ[3 * i], y = XYZ[3 * i + 1], q = XYZ[3 * i + 2];
    if (q > z) continue;
    var w = m3 * x + m7 * y + m11 * q + m15;
    if (w <= 0) continue;                          // behind a perspective camera
    var dx = Math.abs(((m0 * x + m4 * y + m8 * q + m12) / w + 1) * 0.5 * W - px);
    if (dx > lim) continue;
    var dy = Math.abs((1 - (m1 * x + m5 * y + m9 * q + m13) / w) * 0.5 * HH - py);
    if (dy > lim) continue;
    var nz = (m2 * x + m6 * y + m10 * q + m14) / w;
    if (nz < -1 || nz > 1 || (h && h[lab[i]])) continue;
    // Chebyshev distance from the cursor's pixel centre to the point's drawn square.
    var d = Math.max(0, Math.max(dx, dy) - half);
    if (d < bestD || (d === bestD && nz < bestZ)) { bestD = d; bestZ = nz; best = i; }
  }
  return best;
}
function project(i) {
  // Client pixel (x, y) of embedded point i on the canvas, and whether it is in front.
  var M = matrices(canvas.width, canvas.height), p = [XYZ[3 * i], XYZ[3 * i + 1], XYZ[3 * i + 2], 1], o = [0, 0, 0, 0];
  for (var q = 0; q < 4; q++) for (var k = 0; k < 4; k++) o[q] += M[k * 4 + q] * p[k];
  return [(o[0] / o[3] + 1) / 2 * canvas.clientWidth, (1 - o[1] / o[3]) / 2 * canvas.clientHeight,
          o[3] > 0 && Math.abs(o[2] / o[3]) <= 1];
}
viewer.project = project; viewer.pickAt = pickAt;

var labelsEl = document.getElementById("axis-labels");
function placeAxisLabels(M) {
  if (!state.axes) { if (labelsEl.innerHTML) labelsEl.innerHTML = ""; return; }
  var names = ["x", "y", "z"], h = "", col = ["#e64040", "#4dd94d", "#598cff"];
  for (var k = 0; k < 3; k++) {
    var p = [-H[0], -H[1], -H[2], 1], o = [0, 0, 0, 0];
    p[k] += 2 * H[k] * 1.15;
    for (var q = 0; q < 4; q++) for (var j = 0; j < 4; j++) o[q] += M[j * 4 + q] * p[j];
    if (o[3] <= 0) continue;
    var x = (o[0] / o[3] + 1) / 2 * canvas.clientWidth, y = (1 - o[1] / o[3]) / 2 * canvas.clientHeight;
    h += "<span style='left:" + x.toFixed(0) + "px;top:" + y.toFixed(0) + "px;color:" + col[k] +
      "'>" + names[k] + " " + (2 * H[k]).toFixed(2) + " m</span>";
  }
  labelsEl.innerHTML = h;
}

// ------------------------------------------------------------------------- panel
document.getElementById("title").textContent = D.name;
document.getElementById("summary").textContent = fmt(D.n_points) + " points" +
  (D.metrics ? "; prediction on this scene: mIoU " + pct(D.metrics.mIoU) + ", OA " +
   pct(D.metrics.OA) + ", mAcc " + pct(D.metrics.mAcc) : "");
var notesHtml = "";
D.notes.forEach(function (s) { notesHtml += "<p class='note'>" + esc(s) + "</p>"; });
document.getElementById("notes").innerHTML = notesHtml;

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
[5000, 10000, 25000, 50000, 100000, 250000, 500000, 1000000, 2000000, 5000000, 10000000]
  .forEach(function (s) { if (s < N) STEPS.push(s); });
if (STEPS.indexOf(D.budget) < 0) STEPS.push(D.budget);
STEPS.push(N);
STEPS = STEPS.filter(function (v, k, a) { return a.indexOf(v) === k; }).sort(function (a, b) { return a - b; });
var budgetIn = document.getElementById("budget");
budgetIn.max = STEPS.length - 1; budgetIn.value = STEPS.indexOf(D.budget);
var sizeIn = document.getElementById("size");
sizeIn.value = state.size;

function updateBudgetText() {
  var drawn = viewer.drawn;
  document.getElementById("budget-val").textContent = fmt(count);
  document.getElementById("size-val").textContent = state.size + " px";
  document.getElementById("clip-val").textContent = state.clip + " %";
  document.getElementById("budget-note").textContent =
    "Drawing " + fmt(drawn) + " of " + fmt(N) + " embedded points" +
    (drawn < count ? " (" + fmt(count) + " shown, less hidden classes and the clip)" : "") +
    (D.n_points > N ? "; the scene has " + fmt(D.n_points) + ", and the file embeds a uniform " +
      "sample of " + fmt(N) + " (--max-points)" : "") +
    ". Points are stored in a seeded random order (seed " + D.seed + "), so any count is a " +
    "uniform sample" + (state.lod === "off" ? "." : "; while the view moves " +
      (state.lod === "auto" ? "a smaller sample, sized to keep it fluid," : "a sample of " +
       fmt(Math.min(state.lod, count))) + " is drawn (level of detail), and every shown " +
      "point again when it stops.");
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
function toggleClass(k) {
  var h = state.hidden[state.mode];
  if (!h) return Promise.resolve();
  if (h[k]) delete h[k]; else h[k] = true;
  colourBuffer(state.mode, state.pattern, true);   // alpha of that class's points
  renderLegend(); recount();
  return redraw();
}
viewer.toggleClass = toggleClass;
document.getElementById("legend").addEventListener("click", function (ev) {
  var e = ev.target.closest(".entry");
  if (e) toggleClass(+e.getAttribute("data-k"));
});

function showInfo(i) {
  var el = document.getElementById("info");
  if (i < 0) { el.textContent = "Click a point to see its class, superpoint and coordinates."; return; }
  var c = D.centre, rows = [];
  rows.push(["point", "#" + fmt(ORDER[i]) + " of the scene"]);
  rows.push(["x, y, z", [XYZ[3 * i] + c[0], XYZ[3 * i + 1] + c[1], XYZ[3 * i + 2] + c[2]].map(function (v) { return v.toFixed(3); }).join(", ") + " m"]);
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
  state.selected = viewer.selected = i; showInfo(i);
  return redraw();
}
viewer.select = select;

function toggle(id, on) { document.getElementById(id).classList.toggle("on", on); }
function setMode(m) {
  if (!D.modes.some(function (x) { return x[0] === m; })) return Promise.resolve();
  state.mode = m; modeSel.value = m; renderLegend(); showInfo(state.selected); recount();
  return redraw();
}
function setPattern(k) {
  if (!NPAT) return Promise.resolve();
  state.pattern = (k + NPAT) % NPAT; patSel.value = state.pattern;
  if (state.mode !== "patterns") return Promise.resolve();
  renderLegend(); showInfo(state.selected);
  return redraw();
}
function setCameraView(back, up) { setView(back, up); return redraw(); }
function resetView() { homeView(); return redraw(); }
function topView() { return setCameraView([0, 0, 1], [0, 1, 0]); }
function frontView() { return setCameraView([0, -2.2, 0.35], [0, 0, 1]); }
function setBackground(dark) {
  state.dark = dark; document.body.className = dark ? "dark" : "light"; toggle("background", !dark);
  return redraw();
}
function setAxes(on) { state.axes = on; toggle("axes", on); return redraw(); }
function setOrtho(on) { state.ortho = on; toggle("ortho", on); return redraw(); }
function setSize(s) {
  state.size = Math.max(1, Math.min(12, s)); sizeIn.value = state.size;
  updateBudgetText(); return redraw();
}
function setShown(n) {
  count = Math.max(0, Math.min(N, Math.round(n))); state.shown = count;
  var k = STEPS.indexOf(count); if (k >= 0) budgetIn.value = k;
  lodCount = Math.min(lodCount, count) || Math.min(count, 250000);
  recount(); return redraw();
}
function setClip(c) {
  state.clip = Math.max(0, Math.min(100, c)); document.getElementById("clip").value = state.clip;
  recount(); return redraw();
}
function setLod(mode) {
  // "auto" (adaptive), "off" (every shown point while moving) or a fixed count.
  var n = parseInt(mode, 10);
  state.lod = mode === "off" ? "off" : n > 0 ? n : "auto";
  if (typeof state.lod === "number") lodCount = state.lod;
  var sel = document.getElementById("lod"), v = String(state.lod);
  if (![].some.call(sel.options, function (o) { return o.value === v; })) {
    var o = document.createElement("option"); o.value = v; o.textContent = fmt(state.lod) + " points";
    sel.appendChild(o);
  }
  sel.value = v; updateBudgetText(); return Promise.resolve();
}
function setDrag(mode) { state.drag = mode; document.getElementById("drag").value = mode; return Promise.resolve(); }
function toPNG() { render(count); return canvas.toDataURL("image/png"); }
function savePNG() {
  var a = document.createElement("a");
  a.download = D.name + ".png"; a.href = toPNG();
  document.body.appendChild(a); a.click(); a.remove();
}
// Camera steps the benchmark and the tests drive, as the mouse does; `frames` finished
// frames, drawn as a moving camera draws them (level of detail on) or at full detail.
function orbit(dx, dy, frames, lod) {
  // With lod, the prefix adapts between frames as a mouse drag's does; the time returned is
  // that of the last frame (the size the drag settles on), else the mean over the frames.
  var t0 = performance.now(), n = 0, last = 0;
  for (var f = 0; f < (frames || 1); f++) {
    var t = performance.now();
    turn(dx, dy);
    n = lod ? Math.min(count, typeof state.lod === "number" ? state.lod : lodCount) : count;
    moving = !!lod; render(n); finish();
    last = performance.now() - t;
    if (lod && state.lod === "auto") adapt(last);
  }
  moving = false;
  var ms = lod ? last : (performance.now() - t0) / (frames || 1);
  viewer.timings.orbit_frame_ms = ms;
  return {ms_per_frame: ms, points: n};
}
Object.assign(viewer, {setMode: setMode, setPattern: setPattern, setSize: setSize,
  setShown: setShown, setClip: setClip, setLod: setLod, setDrag: setDrag, resetView: resetView,
  topView: topView, frontView: frontView, setOrtho: setOrtho, setAxes: setAxes,
  setBackground: setBackground, toPNG: toPNG, savePNG: savePNG, orbit: orbit,
  camera: function () { return JSON.parse(JSON.stringify(cam)); },
  lodCount: function () { return Math.min(count, lodCount); }});

modeSel.addEventListener("change", function () { setMode(modeSel.value); });
patSel.addEventListener("change", function () { setPattern(+patSel.value); });
sizeIn.addEventListener("change", function () { setSize(+sizeIn.value); });
budgetIn.addEventListener("input", function () {
  document.getElementById("budget-val").textContent = fmt(STEPS[+budgetIn.value]); });
budgetIn.addEventListener("change", function () { setShown(STEPS[+budgetIn.value]); });
document.getElementById("lod").addEventListener("change", function (ev) { setLod(ev.target.value); });
document.getElementById("clip").addEventListener("change", function (ev) { setClip(+ev.target.value); });
document.getElementById("reset").addEventListener("click", resetView);
document.getElementById("view-top").addEventListener("click", topView);
document.getElementById("view-front").addEventListener("click", frontView);
document.getElementById("ortho").addEventListener("click", function () { setOrtho(!state.ortho); });
document.getElementById("axes").addEventListener("click", function () { setAxes(!state.axes); });
document.getElementById("background").addEventListener("click", function () { setBackground(!state.dark); });
document.getElementById("png").addEventListener("click", savePNG);
document.getElementById("drag").addEventListener("change", function (ev) { setDrag(ev.target.value); });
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
  else if (k === "p" || k === "P") savePNG();
  else return;
  ev.preventDefault();
});

// Mouse: left drag per the "drag" menu, right or Shift+drag pans, wheel zooms; a press and
// release that did not move selects the point under the cursor.
var press = null;
canvas.addEventListener("contextmenu", function (ev) { ev.preventDefault(); });
canvas.addEventListener("pointerdown", function (ev) {
  press = {x: ev.clientX, y: ev.clientY, lx: ev.clientX, ly: ev.clientY, moved: 0,
           how: ev.button === 2 || ev.shiftKey ? "pan" : ev.button === 1 ? "zoom" : state.drag};
  if (canvas.setPointerCapture) { try { canvas.setPointerCapture(ev.pointerId); } catch (e) { /* synthetic */ } }
});
canvas.addEventListener("pointermove", function (ev) {
  if (!press) return;
  var dx = ev.clientX - press.lx, dy = ev.clientY - press.ly;
  press.lx = ev.clientX; press.ly = ev.clientY;
  press.moved += Math.abs(dx) + Math.abs(dy);
  if (press.moved < 4) return;
  if (press.how === "pan") pan(dx, dy);
  else if (press.how === "zoom") zoom(Math.exp(dy * 0.01));
  else turn(dx, dy);
  moved();
});
window.addEventListener("pointerup", function (ev) {
  if (!press) return;
  var p = press; press = null;
  if (p.moved < 4 && ev.target === canvas) {
    var r = canvas.getBoundingClientRect(), i = pickAt(ev.clientX - r.left, ev.clientY - r.top);
    if (i >= 0) select(i); else redraw();
  } else if (p.moved >= 4) { moving = false; request(); }
});
canvas.addEventListener("wheel", function (ev) {
  ev.preventDefault(); zoom(Math.exp(ev.deltaY * (ev.deltaMode === 1 ? 0.05 : 0.0015))); moved();
}, {passive: false});
canvas.addEventListener("dblclick", function () { resetView(); });
window.addEventListener("resize", function () { request(); });

try {
  renderLegend();
  var tDraw = performance.now();
  count = Math.min(D.budget, N);
  recount();
  bindColours();
  render(count); finish();
  viewer.timings.first_draw_ms = performance.now() - T0;
  viewer.timings.first_render_ms = performance.now() - tDraw;
  document.getElementById("loading").style.display = "none";
  requestAnimationFrame(function () { requestAnimationFrame(function () {
    viewer.timings.first_frame_ms = performance.now() - T0;
    viewer.timings.first_frame_since_navigation_ms = performance.now();
    viewer.ready = true;
    document.body.setAttribute("data-ready", "1");
  }); });
} catch (err) { fail(err); }
})();
"""
