// qftsynth shape: the page. State lives on the server (GET /api/state); an edit is
// drawn at once from the elements here, then sent (PUT /api/design) and the
// server's margins and stability replace the local view when it answers.
"use strict";

const App = {
  chart: null,        // GET /api/chart (bounds, nominal plant, tracking band)
  state: null,        // GET /api/state
  local: null,        // {controller: [...], prefilter: [...] | null} as drawn now
  selected: null,     // index of the selected controller element
  shown: null,        // per design frequency: bound drawn?
  tiles: null,        // phase periods the bounds are drawn over
  T: null,            // sampling period, or null
  pending: null,      // debounce timer of a PUT
  redrawMs: [],       // redraw times after edits (benchmarks/bench_shape.py)
  fsel: 0,            // a multi-loop problem: the prefilter on the prefilter page
  stepSel: 0,         // a multi-loop check: the step entry shown
};
const MARGIN = { l: 62, r: 18, t: 28, b: 48 };
const M_DB = [-20, -12, -6, -3, -1, 0, 0.5, 1, 2, 3, 6, 12];

// ---------------------------------------------------------------- server --
async function api(method, path, body) {
  const opt = { method, headers: {} };
  if (body !== undefined) { opt.body = JSON.stringify(body); opt.headers["Content-Type"] = "application/json"; }
  const r = await fetch(path, opt);
  const data = await r.json();
  if (!r.ok) { const e = new Error(data.error || r.statusText); e.status = r.status; e.key = data.key; throw e; }
  return data;
}

function message(text, info) {
  const m = document.getElementById("message");
  m.textContent = text; m.className = "message" + (info ? " info" : ""); m.hidden = false;
  clearTimeout(message.timer);
  message.timer = setTimeout(() => { m.hidden = true; }, info ? 2500 : 6000);
}

// the design as drawn, for PUT /api/design and /api/preview: a multi-loop problem's
// loop on this page's chart (``loop``, so that a change made while another tab put
// another loop on the chart goes to the loop it was made on) and its prefilters
function payloadElements() {
  if (!App.state.loops) return { controller: App.local.controller, prefilter: App.local.prefilter };
  return { controller: App.local.controller, loop: App.state.loops.active, prefilters: App.local.prefilters };
}

async function send(label) {
  clearTimeout(App.pending); App.pending = null;
  try {
    const elements = payloadElements();
    const st = await api("PUT", "/api/design", { elements, version: App.state.version, label });
    adopt(st);
  } catch (e) {
    message(e.message);
    if (e.status === 409 || e.status === 400) adopt(await api("GET", "/api/state"));
  }
}

// live margins while a point is dragged or a slider moved: the server's margins of
// the design as drawn, one request in flight at a time, nothing made a step
async function preview() {
  if (App.previewing) { App.previewAgain = true; return; }
  App.previewing = true;
  try {
    const p = await api("POST", "/api/preview", { elements: payloadElements() });
    if (App.previewing) { App.live = p; renderSummary(); renderMargins(); }
  } catch (e) { /* a move no design makes yet: the last margins stay */ }
  App.previewing = false;
  if (App.previewAgain) { App.previewAgain = false; preview(); }
}

function sendSoon(label) {
  clearTimeout(App.pending);
  App.pending = setTimeout(() => send(label), 350);
}

async function adopt(st) {
  App.state = st;
  App.previewing = false; App.previewAgain = false; App.live = null;
  App.local = JSON.parse(JSON.stringify(st.elements));
  if (st.view !== App.view) await newView(st);
  renderAll();
}

// a multi-loop problem: another loop on the chart, or the other loops changed, so
// its bounds and plant did: fetch them and draw the chart afresh
async function newView(st) {
  App.view = st.view;
  App.chart = await api("GET", "/api/chart");
  App.range = null; App.tiles = null;
  App.shown = App.chart.bounds.map(() => true);
  if (App.svg) { App.svg.dots.textContent = ""; }
  renderToggles();
  renderLoops();
  drawNichols(true);
  App.drawnView = st.view;  // (the chart of this view is drawn)
}

function renderLoops() {
  const box = document.getElementById("loops"), L = App.state.loops;
  if (!L) { box.hidden = true; return; }
  box.hidden = false;
  box.innerHTML = "on the chart: ";
  L.labels.forEach((label, i) => {
    const b = document.createElement("button");
    b.textContent = label; b.className = "looptab" + (L.active === i + 1 ? " on" : "");
    b.onclick = async () => {
      document.getElementById("status").textContent = `${label}: its bounds with the other loops closed …`;
      try { await adopt(await api("POST", "/api/loop", { loop: i + 1 })); } catch (e) { message(e.message); }
    };
    box.appendChild(b);
  });
  box.append(L.cascade ? ` (the other loop closed with its controller): ${L.plant}` : ` (the other loops closed with their controllers): ${L.plant}`);
  document.getElementById("gvar").textContent = ` of ${L.labels[L.active - 1]}`;
}

// ------------------------------------------------------------------ loop --
function loopOf(els) {
  const c = App.chart, zpk = QE.toZpk(els, App.T);
  const g = QE.response(zpk, c.omega, App.T);
  const n = c.omega.length, mag = new Float64Array(n), ph = new Float64Array(n);
  const re = new Float64Array(n), im = new Float64Array(n);
  let prev = null, shift = 0;
  for (let i = 0; i < n; i++) {
    re[i] = g.re[i] * c.plant_re[i] - g.im[i] * c.plant_im[i];
    im[i] = g.re[i] * c.plant_im[i] + g.im[i] * c.plant_re[i];
    mag[i] = 10 * Math.log10(re[i] * re[i] + im[i] * im[i]);
    let p = Math.atan2(im[i], re[i]) * 180 / Math.PI;
    if (prev === null) { while (p > 0) p -= 360; while (p <= -360) p += 360; }
    else { p += shift; while (p - prev > 180) { p -= 360; shift -= 360; } while (p - prev < -180) { p += 360; shift += 360; } }
    ph[i] = p; prev = p;
  }
  return { mag, ph, re, im };
}

function designIndex() {
  const c = App.chart, out = [];
  for (const b of c.bounds) {
    let best = 0, d = Infinity;
    for (let i = 0; i < c.omega.length; i++) { const e = Math.abs(Math.log(c.omega[i] / b.omega)); if (e < d) { d = e; best = i; } }
    out.push(best);
  }
  return out;
}

function colour(j, n) { return `hsl(${Math.round(300 * j / Math.max(1, n - 1))}, 75%, 42%)`; }

function boundTraces(j, tiles) {
  // the forbidden region of design frequency j, filled lightly, and its edges:
  // each interval slot's runs of phases, the upper edge forward and the lower back
  const c = App.chart, b = c.bounds[j], ph = c.phase_deg, n = ph.length;
  const fx = [], fy = [], ex = [], ey = [];
  const edge = (x, y) => { ex.push(Math.abs(y) >= 999 ? null : x); ey.push(Math.abs(y) >= 999 ? null : y); };
  for (const e of b.edges) {
    for (const t of tiles) {
      let i = 0;
      while (i <= n) {
        if (e.lo[i % n] === null) { i++; continue; }
        const run = [];
        while (i <= n && e.lo[i % n] !== null) { run.push(i); i++; }
        const xs = run.map((q) => ph[q % n] + 360 * (t + 1 + (q === n ? 1 : 0)));
        run.forEach((q, r) => { fx.push(xs[r]); fy.push(e.hi[q % n]); });
        for (let r = run.length - 1; r >= 0; r--) { fx.push(xs[r]); fy.push(e.lo[run[r] % n]); }
        fx.push(null); fy.push(null);
        const closed = run.every((q) => Math.abs(e.lo[q % n]) < 999);
        run.forEach((q, r) => edge(xs[r], e.hi[q % n]));
        if (closed) { for (let r = run.length - 1; r >= 0; r--) edge(xs[r], e.lo[run[r] % n]); edge(xs[0], e.hi[run[0] % n]); }
        else { ex.push(null); ey.push(null); run.forEach((q, r) => edge(xs[r], e.lo[q % n])); }
        ex.push(null); ey.push(null);
      }
    }
  }
  const col = colour(j, c.bounds.length);
  return [
    { x: fx, y: fy, mode: "lines", type: "scatter", fill: "toself", fillcolor: col.replace("hsl", "hsla").replace(")", ", 0.045)"),
      line: { width: 0 }, hoverinfo: "skip", visible: App.shown[j], showlegend: false },
    { x: ex, y: ey, mode: "lines", type: "scatter", hoverinfo: "skip", name: `ω = ${fmt(b.omega)}`,
      line: { color: col, width: 1.6 }, visible: App.shown[j], showlegend: false },
  ];
}

function mCircles(tiles) {
  const x = [], y = [];
  for (const mdb of M_DB) {
    const M = Math.pow(10, mdb / 20);
    for (const root of [1, -1]) {
      for (const t of tiles) {
        for (let i = 0; i <= 360; i++) {
          const phi = (-360 + i) * Math.PI / 180, cs = Math.cos(phi);
          let l = null;
          if (Math.abs(M - 1) < 1e-9) { if (root > 0 && cs < -1e-6) l = -1 / (2 * cs); }
          else {
            const A = 1 - M * M, B = -2 * M * M * cs, C = -M * M, D = B * B - 4 * A * C;
            if (D >= 0) { const v = (-B + root * Math.sqrt(D)) / (2 * A); if (v > 0) l = v; }
          }
          x.push(l === null ? null : -360 + i + 360 * (t + 1));
          y.push(l === null ? null : 20 * Math.log10(l));
        }
        x.push(null); y.push(null);
      }
    }
  }
  return { x, y, mode: "lines", type: "scatter", hoverinfo: "skip", name: "M-circles",
    line: { color: "#aaa", width: 0.7, dash: "dot" }, showlegend: false };
}

function tilesFor(loop) {
  const idx = designIndex();
  let lo = -360, hi = 0;
  for (const i of idx) { lo = Math.min(lo, loop.ph[i]); hi = Math.max(hi, loop.ph[i]); }
  const out = [];
  for (let t = Math.floor(lo / 360); t < Math.ceil(hi / 360); t++) out.push(t);
  return out;
}

function initialRange(loop, tiles) {
  // the window of the static plots (io/plots.py): the bounds' edges, 1st to 99th
  // percentile, 10 dB more each side, and the loop at the design frequencies
  if (App.range) return App.range;
  const v = [];
  for (const b of App.chart.bounds) for (const e of b.edges) for (const side of ["lo", "hi"]) for (const q of e[side]) if (q !== null && Math.abs(q) < 999) v.push(q);
  v.sort((a, b) => a - b);
  let lo = v.length ? v[Math.floor(0.01 * (v.length - 1))] - 10 : -40, hi = v.length ? v[Math.ceil(0.99 * (v.length - 1))] + 10 : 60;
  for (const i of designIndex()) if (isFinite(loop.mag[i])) { lo = Math.min(lo, loop.mag[i] - 5); hi = Math.max(hi, loop.mag[i] + 5); }
  App.range = { x: [360 * tiles[0], 360 * (tiles[tiles.length - 1] + 1)], y: [Math.max(lo, -160), Math.min(hi, 220)] };
  return App.range;
}

// The loop and its design-frequency points are drawn on an SVG layer of our own over
// the plot area (plotly draws the bounds and M-circles, which do not change with G):
// an edit redraws one path and a few dots instead of the whole plot.
const SVGNS = "http://www.w3.org/2000/svg";

function overlay() {
  if (App.svg) return App.svg;
  const gd = document.getElementById("nichols");
  gd.style.position = "relative";
  const svg = document.createElementNS(SVGNS, "svg");
  svg.id = "loop-layer";
  // a compositor layer of its own: moving the loop repaints this layer only
  svg.style.cssText = "position:absolute; pointer-events:none; overflow:hidden; z-index:5; will-change:transform";
  const path = document.createElementNS(SVGNS, "path");
  path.setAttribute("fill", "none"); path.setAttribute("stroke", "#000"); path.setAttribute("stroke-width", "2.2");
  svg.appendChild(path);
  const dots = document.createElementNS(SVGNS, "g");
  svg.appendChild(dots);
  gd.appendChild(svg);
  App.svg = { svg, path, dots };
  return App.svg;
}

function drawOverlay(ranges) {
  const gd = document.getElementById("nichols"), o = overlay(), loop = App.loop;
  if (!gd.layout || !gd.layout.xaxis || !loop) return;
  const xr = ranges ? ranges.x : gd.layout.xaxis.range, yr = ranges ? ranges.y : gd.layout.yaxis.range;
  const w = gd.clientWidth - MARGIN.l - MARGIN.r, h = gd.clientHeight - MARGIN.t - MARGIN.b;
  if (w <= 0 || h <= 0) return;  // (the chart's page is hidden)
  o.svg.style.left = MARGIN.l + "px"; o.svg.style.top = MARGIN.t + "px";
  o.svg.setAttribute("width", w); o.svg.setAttribute("height", h);
  const sx = w / (xr[1] - xr[0]), sy = h / (yr[1] - yr[0]);
  const X = (v) => ((v - xr[0]) * sx).toFixed(1), Y = (v) => ((yr[1] - v) * sy).toFixed(1);
  let d = "", pen = "M";
  for (let i = 0; i < loop.ph.length; i++) {
    if (!isFinite(loop.mag[i]) || Math.abs(loop.mag[i]) > 1e4) { pen = "M"; continue; }
    d += pen + X(loop.ph[i]) + "," + Y(loop.mag[i]); pen = "L";
  }
  o.path.setAttribute("d", d);
  const idx = designIndex(), n = idx.length;
  if (o.dots.childNodes.length !== 2 * n) {
    o.dots.textContent = "";
    idx.forEach((_, j) => {
      const c = document.createElementNS(SVGNS, "circle");
      c.setAttribute("r", 5); c.setAttribute("fill", colour(j, n)); c.setAttribute("stroke", "#000");
      const t = document.createElementNS(SVGNS, "text");
      t.setAttribute("fill", colour(j, n)); t.setAttribute("font-size", "11"); t.textContent = fmt(App.chart.bounds[j].omega);
      o.dots.append(c, t);
    });
  }
  idx.forEach((i, j) => {
    const c = o.dots.childNodes[2 * j], t = o.dots.childNodes[2 * j + 1];
    c.setAttribute("cx", X(loop.ph[i])); c.setAttribute("cy", Y(loop.mag[i]));
    const right = +X(loop.ph[i]) > w - 40;  // near the right edge: the label on the left
    t.setAttribute("x", +X(loop.ph[i]) + (right ? -7 : 7)); t.setAttribute("y", +Y(loop.mag[i]) - 6);
    t.setAttribute("text-anchor", right ? "end" : "start");
  });
}

function drawNichols(full) {
  const gd = document.getElementById("nichols");
  const t0 = performance.now();
  const loop = loopOf(App.local.controller);
  App.loop = loop;
  const tiles = tilesFor(loop);
  const newTiles = !App.tiles || tiles.join() !== App.tiles.join();
  if (full || newTiles || !gd.data) {
    App.tiles = tiles;
    const traces = [mCircles(tiles)];
    App.chart.bounds.forEach((_, j) => traces.push(...boundTraces(j, tiles)));
    const layout = {
      margin: MARGIN, xaxis: { title: { text: "open-loop phase [deg]" }, zeroline: false, dtick: 45, range: initialRange(loop, tiles).x },
      yaxis: { title: { text: "open-loop magnitude [dB]" }, zeroline: false, range: initialRange(loop, tiles).y },
      dragmode: "zoom", hovermode: false, showlegend: false, uirevision: "keep",
      title: { text: `${App.state.loops ? App.state.loops.chart + (App.state.loops.cascade ? " (the other loop closed)" : " (the others closed)") : App.state.problem.name}: QFT bounds and the nominal loop L0 = ${App.T == null ? "G(s)·P0(s)" : "G(z)·P0d(z)"}`, font: { size: 13 } },
    };
    Plotly.react(gd, traces, layout, { displaylogo: false, responsive: true, doubleClick: "reset" });
  }
  drawOverlay();
  const ms = performance.now() - t0;
  App.redrawMs.push(ms);
  return ms;
}

function followZoom() {
  const gd = document.getElementById("nichols");
  const rangesOf = (ev) => {
    const x0 = ev["xaxis.range[0]"], x1 = ev["xaxis.range[1]"], y0 = ev["yaxis.range[0]"], y1 = ev["yaxis.range[1]"];
    const xr = gd.layout.xaxis.range, yr = gd.layout.yaxis.range;
    return { x: [x0 ?? xr[0], x1 ?? xr[1]], y: [y0 ?? yr[0], y1 ?? yr[1]] };
  };
  gd.on("plotly_relayouting", (ev) => drawOverlay(rangesOf(ev)));
  gd.on("plotly_relayout", () => drawOverlay());
  new ResizeObserver(() => setTimeout(() => drawOverlay(), 60)).observe(gd);
}

// --------------------------------------------------------------- drag -----
function axes() {
  const gd = document.getElementById("nichols");
  const xr = gd.layout.xaxis.range, yr = gd.layout.yaxis.range;
  const rect = gd.getBoundingClientRect();
  const w = rect.width - MARGIN.l - MARGIN.r, h = rect.height - MARGIN.t - MARGIN.b;
  return {
    toData: (px, py) => [xr[0] + (px - rect.left - MARGIN.l) / w * (xr[1] - xr[0]), yr[1] - (py - rect.top - MARGIN.t) / h * (yr[1] - yr[0])],
    toPx: (x, y) => [rect.left + MARGIN.l + (x - xr[0]) / (xr[1] - xr[0]) * w, rect.top + MARGIN.t + (yr[1] - y) / (yr[1] - yr[0]) * h],
    inside: (px, py) => px > rect.left + MARGIN.l && px < rect.right - MARGIN.r && py > rect.top + MARGIN.t && py < rect.bottom - MARGIN.b,
  };
}

function nearestLoopPoint(px, py) {
  // a design frequency's dot first (where the loop's points crowd, at high
  // frequencies, the dot is what the user aims at), else the nearest loop point
  const ax = axes(), loop = App.loop;
  for (const i of designIndex()) {
    const [qx, qy] = ax.toPx(loop.ph[i], loop.mag[i]);
    if (Math.hypot(qx - px, qy - py) <= 8) return i;
  }
  let best = -1, d = 14;
  for (let i = 0; i < loop.ph.length; i++) {
    if (!isFinite(loop.mag[i])) continue;
    const [qx, qy] = ax.toPx(loop.ph[i], loop.mag[i]);
    const e = Math.hypot(qx - px, qy - py);
    if (e < d) { d = e; best = i; }
  }
  return best;
}

// the kinds an element solved from a drag can be (the z-plane roots cannot)
const DRAGGABLE = ["gain", "real_zero", "real_pole", "lead_lag", "complex_pole", "complex_zero", "notch", "integrator", "differentiator"];

function dragTo(start, i, x, y) {
  // the loop point at omega[i] from (start.ph, start.mag) to (x, y): solve the element
  const w = App.chart.omega[i];
  const c = [Math.pow(10, (y - start.mag) / 20) * Math.cos((x - start.ph) * Math.PI / 180),
    Math.pow(10, (y - start.mag) / 20) * Math.sin((x - start.ph) * Math.PI / 180)];
  const els = JSON.parse(JSON.stringify(start.els));
  const mode = document.getElementById("dragmode").value;
  let gi = els.findIndex((e) => e.kind === "gain");
  if (gi < 0) { els.unshift({ kind: "gain", k: 1 }); gi = 0; }
  let sol, at = -1;
  const dph = x - start.ph;  // (unwrapped: an integrator's order may be 3 or 4)
  if (mode === "gain") { sol = QE.solveT("gain", c, w, els[gi], App.T); at = gi; }
  else if (mode === "selected") {
    at = start.selected;
    if (at === null || at === undefined || at >= els.length) return null;
    const old = els[at];
    if (!DRAGGABLE.includes(old.kind)) return null;
    sol = QE.solveT(old.kind, c, w, old, App.T, dph);
  } else { sol = QE.solveT(mode, c, w, null, App.T, dph); }
  if (!sol) return null;
  if (at >= 0) els[at] = sol.el; else els.push(sol.el);
  if (sol.gain !== 1 && isFinite(sol.gain) && sol.gain > 0) {
    const g = els.findIndex((e) => e.kind === "gain");
    els[g] = { kind: "gain", k: els[g].k * sol.gain };
  }
  return els;
}

function installDrag() {
  const gd = document.getElementById("nichols");
  let drag = null;
  gd.addEventListener("mousedown", (ev) => {
    if (ev.button !== 0 || !App.loop) return;
    const i = nearestLoopPoint(ev.clientX, ev.clientY);
    if (i < 0) return;
    ev.stopPropagation(); ev.preventDefault();
    drag = { i, ph: App.loop.ph[i], mag: App.loop.mag[i], els: JSON.parse(JSON.stringify(App.local.controller)), selected: App.selected, moved: false };
  }, true);
  window.addEventListener("mousemove", (ev) => {
    if (!drag) { pointer(ev); return; }
    const [x, y] = axes().toData(ev.clientX, ev.clientY);
    const els = dragTo(drag, drag.i, x, y);
    if (els) { App.local.controller = els; drag.moved = true; drawNichols(false); renderElements("g"); preview(); }
    pointerText(x, y, App.chart.omega[drag.i]);
    if (!els) document.getElementById("pointer").textContent += `   — no ${document.getElementById("dragmode").selectedOptions[0].text.replace(/^a new |^the /, "")} gives this move`;
  }, true);
  window.addEventListener("mouseup", () => {
    if (!drag) return;
    const moved = drag.moved, mode = document.getElementById("dragmode").value;
    drag = null;
    if (moved) send(`drag (${mode})`);
  }, true);
}

function pointerText(x, y, w) {
  const l = Math.pow(10, y / 20), p = x * Math.PI / 180;
  const L = [l * Math.cos(p), l * Math.sin(p)], T = QE.div(L, [1 + L[0], L[1]]);
  const tdb = 20 * Math.log10(QE.abs(T)), tph = Math.atan2(T[1], T[0]) * 180 / Math.PI;
  document.getElementById("pointer").textContent =
    (w ? `ω ${fmt(w)} rad/s  ` : "") + `open loop ∠${x.toFixed(1)}° ${y.toFixed(2)} dB   closed loop |T| ${tdb.toFixed(2)} dB ∠${tph.toFixed(1)}°`;
}

function pointer(ev) {
  if (!App.loop || document.getElementById("page-loop").hidden) return;
  const ax = axes();
  if (!ax.inside(ev.clientX, ev.clientY)) return;
  const [x, y] = ax.toData(ev.clientX, ev.clientY);
  const i = nearestLoopPoint(ev.clientX, ev.clientY);
  pointerText(x, y, i >= 0 ? App.chart.omega[i] : null);
  document.getElementById("nichols").style.cursor = i >= 0 ? "grab" : "";
}

// ------------------------------------------------------------ elements ----
function fmt(v, digits) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "string") return v;
  return String(Number(Number(v).toPrecision(digits || 4)));
}

// the prefilter's element list on the page: a multi-loop problem's selected f_i
function fList() {
  if (!App.state.loops) return App.local.prefilter;
  return App.local.prefilters ? App.local.prefilters[App.fsel] : null;
}

function renderElements(which) {
  const box = document.getElementById(which + "-elements");
  const list = which === "g" ? App.local.controller : fList();
  box.innerHTML = "";
  if (!list) { box.textContent = App.state.loops ? "none (F = I)" : "none (F = 1)"; return; }
  list.forEach((el, idx) => {
    const div = document.createElement("div");
    div.className = "el" + (which === "g" && App.selected === idx ? " sel" : "");
    const k = document.createElement("span");
    k.className = "kind"; k.textContent = QE.LABEL[el.kind];
    k.title = "select (for dragging the selected element)";
    k.onclick = () => { App.selected = which === "g" ? idx : App.selected; renderElements("g"); };
    div.appendChild(k);
    for (const p of QE.PARAMS[el.kind]) {
      const span = document.createElement("span"); span.className = "p";
      const isDb = el.kind === "gain";
      span.append(isDb ? "k [dB] " : p.replace("_deg", " [°]").replace("omega", "ω") + " ");
      const num = document.createElement("input");
      num.type = "number"; num.step = "any";
      num.value = isDb ? (20 * Math.log10(Math.abs(el.k))).toFixed(3) : fmt(el[p], 6);
      num.dataset.param = p;
      num.onchange = () => {
        const v = parseFloat(num.value);
        if (!isFinite(v)) return message(`${p}: not a number`);
        el[p] = isDb ? Math.sign(el.k || 1) * Math.pow(10, v / 20) : v;
        edited(which, `edit ${QE.LABEL[el.kind]}`);
      };
      span.appendChild(num);
      if (p === "omega" || p === "k" || p === "phase_deg" || p.startsWith("zeta")) {
        const sl = document.createElement("input");
        sl.type = "range"; sl.min = 0; sl.max = 1000;
        const [a, b, log] = p === "k" ? [-60, 200, false] : p === "phase_deg" ? [-85, 85, false] : p.startsWith("zeta") ? [0.005, 0.995, false] : [Math.log10(App.chart.omega[0]) - 1, Math.log10(App.chart.omega[App.chart.omega.length - 1]) + 1, true];
        const cur = p === "k" ? 20 * Math.log10(Math.abs(el.k)) : log ? Math.log10(Math.abs(el[p])) : el[p];
        sl.value = Math.round(1000 * (cur - a) / (b - a));
        sl.oninput = () => {
          const v = a + (b - a) * sl.value / 1000;
          el[p] = p === "k" ? Math.sign(el.k || 1) * Math.pow(10, v / 20) : log ? Math.sign(el[p] || 1) * Math.pow(10, v) : v;
          num.value = p === "k" ? v.toFixed(3) : fmt(el[p], 6);
          edited(which, `slide ${QE.LABEL[el.kind]}`, true);
        };
        span.appendChild(sl);
      }
      div.appendChild(span);
    }
    const del = document.createElement("button");
    del.className = "del"; del.textContent = "×"; del.title = "delete";
    del.onclick = () => { list.splice(idx, 1); if (which === "g") App.selected = null; edited(which, `delete ${QE.LABEL[el.kind]}`); renderElements(which); };
    div.appendChild(del);
    box.appendChild(div);
  });
}

function edited(which, label, soon) {
  if (which === "g") drawNichols(false); else drawPrefilter();
  if (soon) { sendSoon(label); if (which === "g") preview(); } else send(label);
}

function addElement(which) {
  const kind = document.getElementById(which + "-add-kind").value;
  const w = App.chart.bounds.length ? App.chart.bounds[Math.floor(App.chart.bounds.length / 2)].omega : 1;
  const el = QE.defaults(kind, w, App.T);
  if (which === "g") { App.local.controller.push(el); App.selected = App.local.controller.length - 1; }
  else if (App.state.loops) {
    if (!App.local.prefilters) App.local.prefilters = App.state.problem.prefilter_labels.map(() => [{ kind: "gain", k: 1 }]);
    App.local.prefilters[App.fsel].push(el);
  } else { if (!App.local.prefilter) App.local.prefilter = [{ kind: "gain", k: 1 }]; App.local.prefilter.push(el); }
  renderElements(which);
  edited(which, `add ${QE.LABEL[kind]}`);
}

// ------------------------------------------------------------- panels -----
function renderSummary() {
  const live = App.live, st = App.state, ns = (live || st).nominal_stability, khf = (live || st).khf_db;
  const worst = (live || st).margins.worst_db;
  const stable = ns.stable === null ? "unknown" : ns.stable ? "stable" : "UNSTABLE";
  document.getElementById("summary").innerHTML =
    (st.loops ? `${st.loops.labels[st.loops.active - 1]}: ` : "") +
    `khf = <b>${fmt(khf)} dB</b>` + (st.khf_db_per_loop ? ` (every loop: ${st.khf_db_per_loop.map((k) => fmt(k)).join(", ")} dB)` : "") + ` &nbsp; nominal closed loop: <span class="badge ${ns.stable ? "ok" : "bad"}">${stable}</span>` +
    ` &nbsp; worst margin: <b>${fmt(worst)} dB</b>` + (live ? " <span class='hint'>(live)</span>" : "");
  const h = st.history;
  document.getElementById("hist").textContent = `step ${h.position + 1} of ${h.length}: ${h.labels[h.position]}`;
  document.getElementById("undo").disabled = h.position === 0;
  document.getElementById("redo").disabled = h.position >= h.length - 1;
  const b = st.busy;
  document.getElementById("status").textContent = b ? `${b.task} … ${b.elapsed_s} s` :
    st.last_job && st.last_job.error ? st.last_job.error : `version ${st.version}`;
  const line = document.getElementById("busy");
  line.hidden = !b;
  line.textContent = b && b.progress.length ? b.progress[b.progress.length - 1] : "";
  document.getElementById("cancel").disabled = !(b && b.cancellable);
  for (const id of ["check", "synth", "band", "fit"]) document.getElementById(id).disabled = !!b;
}

function renderMargins() {
  const m = App.live ? App.live.margins : App.state.margins, names = Object.keys(m.specs);
  let html = "<table class='m'><tr><th>spec \\ ω</th>" + m.omega.map((w) => `<th>${fmt(w)}</th>`).join("") + "</tr>";
  for (const n of names) {
    html += `<tr><th>${n}</th>` + m.specs[n].map((v) => {
      if (v === null) return "<td>·</td>";
      if (v === "inf") return "<td class='ok'>∞</td>";
      if (typeof v !== "number") return "<td class='bad'>−∞</td>";  // ("-inf": deep inside)
      return `<td class='${v < 0 ? "bad" : v < 1 ? "tight" : "ok"}'>${v.toFixed(2)}</td>`;
    }).join("") + "</tr>";
  }
  document.getElementById("margins").innerHTML = html + "</table><div class='hint'>distance of L0 from each spec's bound; negative: inside the forbidden region</div>";
}

function renderToggles() {
  const box = document.getElementById("toggles");
  box.innerHTML = "bounds: ";
  const all = document.createElement("button"); all.textContent = "all on";
  const none = document.createElement("button"); none.textContent = "all off";
  all.onclick = () => { App.shown.fill(true); renderToggles(); drawNichols(true); };
  none.onclick = () => { App.shown.fill(false); renderToggles(); drawNichols(true); };
  box.append(all, " ", none, " ");
  App.chart.bounds.forEach((b, j) => {
    const lab = document.createElement("label"), cb = document.createElement("input");
    cb.type = "checkbox"; cb.checked = App.shown[j];
    cb.onchange = () => { App.shown[j] = cb.checked; Plotly.restyle("nichols", { visible: cb.checked }, [1 + 2 * j, 2 + 2 * j]); };
    lab.style.color = colour(j, App.chart.bounds.length);
    lab.append(cb, ` ω=${fmt(b.omega)}`);
    box.appendChild(lab);
  });
}

function drawPrefilter() {
  const gd = document.getElementById("fchart"), c = App.chart, multi = !!App.state.loops;
  if (document.getElementById("page-prefilter").hidden) return;
  renderFsel();
  const track = multi ? (c.prefilter_tracking || [])[App.fsel] : c.tracking;
  if (!track) { gd.textContent = "The problem has no tracking spec: no prefilter."; return; }
  const w = track.omega, fl = fList();
  const f = fl ? QE.response(QE.toZpk(fl, App.T), w, App.T) : null;
  const fdb = f ? w.map((_, i) => 20 * Math.log10(Math.hypot(f.re[i], f.im[i]))) : w.map(() => 0);
  const traces = [{ x: w, y: fdb, name: multi ? `|${App.state.problem.prefilter_labels[App.fsel].split(" ")[0]}|` : "|F|", line: { color: "#000", width: 2.2 } }];
  const b = App.state.band && (multi ? (App.state.band.entries ? { ...App.state.band.entries[App.fsel], version: App.state.band.version } : null) : App.state.band);
  if (b) {
    traces.push({ x: b.omega, y: b.hi_db, name: "upper: upper/max|T|", line: { color: "#c22", dash: "dash" } });
    traces.push({ x: b.omega, y: b.lo_db, name: "lower: lower/min|T|", line: { color: "#292", dash: "dash" } });
  }
  document.getElementById("band-note").textContent = b ? (b.version === App.state.version ? "band of the current G" :
    `band of version ${b.version} (G may have changed since: compute it again)`) : "no band yet";
  Plotly.react(gd, traces, { margin: MARGIN, xaxis: { type: "log", title: { text: "ω [rad/s]" } },
    yaxis: { title: { text: "|F| [dB]" } }, title: { text: multi ? `${App.state.problem.prefilter_labels[App.fsel]}: its magnitude against the band the loops leave` : "the prefilter's magnitude against the band G leaves", font: { size: 13 } },
    legend: { orientation: "h" } }, { displaylogo: false, responsive: true });
}

// a multi-loop problem: which tracked reference's prefilter the page shows
function renderFsel() {
  const box = document.getElementById("fsel"), labels = App.state.loops ? App.state.problem.prefilter_labels : [];
  box.hidden = labels.length < 2;
  if (box.hidden || box.childElementCount === labels.length) {
    Array.from(box.children).forEach((b, i) => b.classList.toggle("on", i === App.fsel));
    return;
  }
  box.textContent = "prefilter: ";
  labels.forEach((label, i) => {
    const b = document.createElement("button");
    b.textContent = label; b.className = "looptab" + (i === App.fsel ? " on" : "");
    b.onclick = () => { App.fsel = i; renderElements("f"); drawPrefilter(); };
    box.appendChild(b);
  });
}

function renderCheck() {
  const ch = App.state.check, head = document.getElementById("check-head");
  if (!ch) { head.textContent = "No check yet: press Check."; document.getElementById("check-table").textContent = ""; return; }
  const cur = ch.version === App.state.version;
  head.innerHTML = `<b>${ch.certified ? "CERTIFIED" : "NOT CERTIFIED"}</b> — check of version ${ch.version}` + (cur ? " (the current design)" : " (the design has changed since)");
  document.getElementById("check-table").textContent = ch.table + (ch.notes.length ? "\n" + ch.notes.map((n) => "note: " + n).join("\n") : "");
  const sel = document.getElementById("clspec"), names = Object.keys(ch.closed_loop);
  if (sel.options.length !== names.length) sel.innerHTML = names.map((n) => `<option>${n}</option>`).join("");
  if (document.getElementById("page-check").hidden) return;
  document.querySelector("#page-check .row").hidden = !names.length;
  document.getElementById("clspec").parentNode.hidden = !names.length;
  if (!names.length) return;
  const spec = sel.value || names[0], cl = ch.closed_loop[spec], tr = [];
  (cl.curves_db || []).forEach((cv, i) => tr.push({ x: ch.omega, y: cv, line: { color: "#9ab", width: 1 }, showlegend: i === 0, name: "plants" }));
  tr.push({ x: ch.omega, y: cl.max_db, name: "max over the family", line: { color: "#000" } });
  if (cl.bound_db) tr.push({ x: ch.omega, y: cl.bound_db, name: "bound", line: { color: "#c22", dash: "dash" } });
  if (cl.lower_db) tr.push({ x: ch.omega, y: cl.lower_db, name: "lower bound", line: { color: "#292", dash: "dash" } });
  Plotly.react("clchart", tr, { margin: { ...MARGIN, b: 90 }, xaxis: { type: "log", title: { text: "ω [rad/s]" } }, yaxis: { title: { text: "dB" } },
    title: { text: `closed loop: ${spec}`, font: { size: 13 } }, legend: { orientation: "h", y: -0.28 } }, { displaylogo: false });
  const sd = document.getElementById("stepchart"), ssel = document.getElementById("stepentry");
  const entries = ch.steps && ch.steps.entries;
  ssel.parentNode.hidden = !entries;
  if (entries && ssel.options.length !== entries.length) { ssel.innerHTML = entries.map((e, i) => `<option value="${i}">${e.label}</option>`).join(""); ssel.value = String(App.stepSel = 0); }
  if (ch.steps) {
    const ent = entries ? entries[Math.min(App.stepSel, entries.length - 1)] : null, ys = ent ? ent.y : ch.steps.y;
    Plotly.react(sd, ys.map((y, i) => ({ x: ch.steps.t, y, line: { width: 1 }, showlegend: false, name: `plant ${i}` })),
      { margin: MARGIN, xaxis: { title: { text: "t [s]" } }, yaxis: { title: { text: ent ? ent.label.split(" ")[0] : "y" } },
        title: { text: ent ? `step responses of the family: ${ent.label}` : "step responses of the family", font: { size: 13 } } }, { displaylogo: false });
  } else sd.textContent = App.state.loops ? "(no step responses: no closed loop of the family is stable)" : "(no step responses: the problem has no tracking spec)";
}

function renderSave() {
  const s = App.state.saved;
  if (!s) return;
  document.getElementById("save-files").innerHTML = "wrote: " + Object.values(s.files).map((f) => `<code>${f}</code>`).join(", ") +
    (s.certificate_included ? " (with the certificate of the check)" : " (no check of this version: design.json without a certificate)");
  document.getElementById("save-toml").textContent = s.hand_design_toml;
  document.getElementById("save-py").textContent = s.python_control;
}

function renderAll() {
  drawNichols(false);
  renderElements("g"); renderElements("f");
  renderSummary(); renderMargins(); renderCheck(); renderSave(); drawPrefilter();
}

// --------------------------------------------------------------- setup ----
function kindOptions(id, kinds) {
  document.getElementById(id).innerHTML = kinds.map((k) => `<option value="${k}">${QE.LABEL[k]}</option>`).join("");
}

async function job(name) {
  const body = name === "fit_prefilter" && App.state.loops ? { entry: App.fsel + 1 } : {};
  try { adopt(await api("POST", "/api/" + name, body)); poll(); } catch (e) { message(e.message); }
}

async function poll() {
  clearTimeout(poll.timer);
  try {
    const st = await api("GET", "/api/state");
    if ((st.version !== App.state.version || st.view !== App.view) && !App.pending) await adopt(st);
    else { App.state = st; renderSummary(); renderCheck(); renderSave(); if (!document.getElementById("page-prefilter").hidden) drawPrefilter(); }
  } catch (e) { document.getElementById("status").textContent = "server not answering: " + e.message; }
  poll.timer = setTimeout(poll, App.state && App.state.busy ? 500 : 2000);
}

async function main() {
  const [chart, st] = await Promise.all([api("GET", "/api/chart"), api("GET", "/api/state")]);
  App.chart = chart; App.T = st.problem.sampling_period;
  App.shown = chart.bounds.map(() => true);
  document.getElementById("problem").textContent = ` — ${st.problem.name}: ${st.problem.description || ""}` + (App.T ? ` (sampled, T = ${App.T} s)` : "");
  document.getElementById("gvar").textContent = App.T ? "(z)" : "(s)";
  const kinds = ["gain", "real_pole", "real_zero", "complex_pole", "complex_zero", "lead_lag", "notch", "integrator", "differentiator"].concat(App.T ? ["z_zero", "z_pole"] : []);
  kindOptions("g-add-kind", kinds); kindOptions("f-add-kind", kinds.filter((k) => k !== "integrator" && k !== "differentiator"));
  App.state = st; App.local = JSON.parse(JSON.stringify(st.elements)); App.view = st.view;
  if (st.loops) {
    document.getElementById("tab-prefilter").hidden = !st.problem.has_tracking;
    document.getElementById("gvar").textContent = ` of ${st.loops.labels[st.loops.active - 1]}`;
    document.getElementById("f-none").textContent = "no prefilters (F = I)";
    document.getElementById("fvar").textContent = " (one per tracked reference)";
    document.getElementById("band").textContent = "Compute the band the loops leave";
  }
  renderLoops();
  renderToggles();
  drawNichols(true);
  renderAll();
  installDrag();
  followZoom();
  document.querySelectorAll(".tab").forEach((b) => b.onclick = () => {
    document.querySelectorAll(".tab").forEach((x) => x.classList.toggle("on", x === b));
    document.querySelectorAll(".page").forEach((p) => { p.hidden = p.id !== "page-" + b.dataset.tab; });
    if (b.dataset.tab === "prefilter") {
      drawPrefilter();
      const band = App.state.band;
      const tracked = App.state.loops ? App.state.problem.has_tracking : App.chart.tracking;
      if (tracked && !App.state.busy && (!band || band.version !== App.state.version)) job("band");
    }
    if (b.dataset.tab === "check") renderCheck();
    window.dispatchEvent(new Event("resize"));
  });
  document.getElementById("undo").onclick = async () => { try { adopt(await api("POST", "/api/undo", { version: App.state.version })); } catch (e) { message(e.message); adopt(await api("GET", "/api/state")); } };
  document.getElementById("redo").onclick = async () => { try { adopt(await api("POST", "/api/redo", { version: App.state.version })); } catch (e) { message(e.message); adopt(await api("GET", "/api/state")); } };
  document.getElementById("check").onclick = () => job("check");
  document.getElementById("synth").onclick = () => job("synthesize");
  document.getElementById("band").onclick = () => job("band");
  document.getElementById("fit").onclick = () => job("fit_prefilter");
  document.getElementById("cancel").onclick = () => job("cancel");
  document.getElementById("g-add").onclick = () => addElement("g");
  document.getElementById("f-add").onclick = () => addElement("f");
  document.getElementById("f-none").onclick = () => {
    if (App.state.loops) App.local.prefilters = null; else App.local.prefilter = null;
    renderElements("f"); edited("f", App.state.loops ? "no prefilters" : "no prefilter");
  };
  document.getElementById("clspec").onchange = renderCheck;
  document.getElementById("stepentry").onchange = (ev) => { App.stepSel = +ev.target.value; renderCheck(); };
  document.getElementById("save").onclick = async () => {
    try { adopt(await api("POST", "/api/save", { name: document.getElementById("save-name").value })); message("saved", true); } catch (e) { message(e.message); }
  };
  document.addEventListener("keydown", (ev) => {
    if (ev.target.tagName === "INPUT") return;
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "z") document.getElementById("undo").click();
    if ((ev.ctrlKey || ev.metaKey) && ev.key === "y") document.getElementById("redo").click();
  });
  poll();
  document.body.dataset.ready = "1";
}

// benchmarks/bench_shape.py: ``n`` edits of the gain; per edit the time until the
// chart is redrawn and painted (local), and until the server's answer is shown
// (margins, stability: round trip)
window.qftBench = async function (n) {
  const paint = () => new Promise((ok) => requestAnimationFrame(() => requestAnimationFrame(ok)));
  const script = [], local = [], round = [];
  for (let k = 0; k < n; k++) {
    const g = App.local.controller.find((e) => e.kind === "gain");
    g.k *= Math.pow(10, (k % 2 ? -0.5 : 0.5) / 20);
    const t0 = performance.now();
    drawNichols(false);
    script.push(performance.now() - t0);
    await paint();
    local.push(performance.now() - t0);
    await send(`bench ${k}`);
    await paint();
    round.push(performance.now() - t0);
  }
  return { script, local, round };
};

main().catch((e) => message("cannot start: " + e.message));
