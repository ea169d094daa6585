// bpp3d web app: shared drawing helpers (plotly's bundled JavaScript, served locally).
"use strict";

const PALETTE = ["#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1",
                 "#ff9da7", "#9c755f", "#bab0ac", "#1f77b4", "#2ca02c", "#d62728", "#9467bd"];

// A box's weight: its kg (a live pallet), its recorded mass (a placements file of bins with
// item densities), else its volume (uniform density); and whether it has a load limit.
function weightOf(p) {
  if (p.kg !== undefined && p.kg !== null) return p.kg;
  if (p.mass !== undefined && p.mass !== null) return p.mass;
  return p.size[0] * p.size[1] * p.size[2];
}
function fragile(p) {
  return (p.max_load_kg !== undefined && p.max_load_kg !== null) ||
         (p.max_load !== undefined && p.max_load !== null && isFinite(p.max_load));
}
// light (pale blue) to heavy (dark red), by weight relative to the heaviest box shown
function weightColor(w, wmax) {
  const t = wmax > 0 ? Math.max(0, Math.min(1, w / wmax)) : 0;
  const lo = [198, 219, 239], hi = [165, 15, 21];
  const c = lo.map((v, i) => Math.round(v + t * (hi[i] - v)));
  return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
}

// The shown boxes' total weight and centre of mass [x, y, z] (null for no boxes).
function loadOf(placements, upto) {
  let m = 0; const c = [0, 0, 0];
  for (let n = 0; n < Math.min(upto, placements.length); n++) {
    const p = placements[n], w = weightOf(p);
    m += w;
    for (let i = 0; i < 3; i++) c[i] += w * (p.pos[i] + p.size[i] / 2);
  }
  return m > 0 ? {mass: m, com: c.map((v) => v / m)} : {mass: 0, com: null};
}

// One Mesh3d for all boxes (12 triangles each) plus their edges, for boxes [0, upto);
// colourBy "order" (a palette by index) or "weight" (light to heavy).
function binTraces(bin, placements, upto, highlight, colourBy) {
  const X = [], Y = [], Z = [], I = [], J = [], K = [], colors = [], text = [];
  const ex = [], ey = [], ez = [];
  const tri = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
               [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]];
  const edges = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                 [0, 4], [1, 5], [2, 6], [3, 7]];
  const shown = Math.min(upto, placements.length);
  let wmax = 0;
  for (let n = 0; n < shown; n++) wmax = Math.max(wmax, weightOf(placements[n]));
  for (let n = 0; n < shown; n++) {
    const p = placements[n];
    const [x, y, z] = p.pos, [a, b, c] = p.size;
    const v = [[x, y, z], [x + a, y, z], [x + a, y + b, z], [x, y + b, z],
               [x, y, z + c], [x + a, y, z + c], [x + a, y + b, z + c], [x, y + b, z + c]];
    const base = X.length;
    const label = `#${n} size ${p.size.join("×")} at (${p.pos.join(", ")})` +
      (colourBy === "weight" ? ` weight ${+weightOf(p).toFixed(3)}` : "") +
      (fragile(p) ? " fragile" : "");
    for (const q of v) { X.push(q[0]); Y.push(q[1]); Z.push(q[2]); text.push(label); }
    const col = n === highlight ? "#ff2d55" : colourBy === "weight"
      ? weightColor(weightOf(p), wmax) : PALETTE[n % PALETTE.length];
    for (const t of tri) { I.push(base + t[0]); J.push(base + t[1]); K.push(base + t[2]);
                           colors.push(col); }
    for (const e of edges) {
      ex.push(v[e[0]][0], v[e[1]][0], null); ey.push(v[e[0]][1], v[e[1]][1], null);
      ez.push(v[e[0]][2], v[e[1]][2], null);
    }
  }
  const [L, W, H] = bin;
  const frame = [[0, 0, 0], [L, 0, 0], [L, W, 0], [0, W, 0], [0, 0, H], [L, 0, H], [L, W, H],
                 [0, W, H]];
  const fx = [], fy = [], fz = [];
  for (const e of edges) {
    fx.push(frame[e[0]][0], frame[e[1]][0], null); fy.push(frame[e[0]][1], frame[e[1]][1], null);
    fz.push(frame[e[0]][2], frame[e[1]][2], null);
  }
  return [
    {type: "mesh3d", x: X, y: Y, z: Z, i: I, j: J, k: K, facecolor: colors, flatshading: true,
     opacity: 1, text: text, hoverinfo: "text", name: "boxes"},
    {type: "scatter3d", mode: "lines", x: ex, y: ey, z: ez, hoverinfo: "skip",
     line: {color: "#222", width: 2}, name: "edges"},
    {type: "scatter3d", mode: "lines", x: fx, y: fy, z: fz, hoverinfo: "skip",
     line: {color: "#888", width: 1}, name: "bin"},
  ];
}

function drawBin(div, bin, placements, upto, highlight, title, colourBy) {
  const [L, W, H] = bin;
  const m = Math.max(L, W, H);
  const layout = {
    margin: {l: 0, r: 0, t: title ? 30 : 0, b: 0}, showlegend: false, title: {text: title || ""},
    scene: {xaxis: {range: [0, L], title: {text: "x"}}, yaxis: {range: [0, W], title: {text: "y"}},
            zaxis: {range: [0, H], title: {text: "z"}}, aspectmode: "manual",
            aspectratio: {x: L / m, y: W / m, z: H / m}, camera: {eye: {x: 1.6, y: -1.6, z: 1.2}}},
    uirevision: "keep",
  };
  Plotly.react(div, binTraces(bin, placements, upto, highlight, colourBy), layout,
               {displaylogo: false, responsive: true});
}

async function api(method, url, body, raw) {
  const opt = {method: method, headers: {}};
  if (body !== undefined) {
    opt.body = raw ? body : JSON.stringify(body);
    opt.headers["Content-Type"] = raw ? "text/plain" : "application/json";
  }
  const r = await fetch(url, opt);
  let data = null;
  try { data = await r.json(); } catch (e) { data = {detail: `HTTP ${r.status}`}; }
  if (!r.ok) {
    const msg = typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail);
    const err = new Error(msg); err.status = r.status; throw err;
  }
  return data;
}

function say(text, isError) {
  const m = document.getElementById("message");
  m.textContent = text || "";
  m.className = isError ? "error" : "";
}

function pct(u) { return (100 * u).toFixed(1) + "%"; }
