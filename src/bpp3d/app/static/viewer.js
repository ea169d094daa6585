"use strict";
let bins = [], cur = 0, step = 0;

function show() {
  const b = bins[cur];
  if (!b) return;
  const n = b.placements.length;
  step = Math.max(0, Math.min(step, n));
  const [L, W, H] = b.bin;
  let vol = 0;
  for (let i = 0; i < step; i++) { const s = b.placements[i].size; vol += s[0] * s[1] * s[2]; }
  document.getElementById("step").textContent = `${step} / ${n}`;
  document.getElementById("slider").max = n;
  document.getElementById("slider").value = step;
  document.getElementById("util").textContent = pct(vol / (L * W * H));
  document.getElementById("util_all").textContent = pct(b.utilization);
  document.getElementById("binsize").textContent = `${L}×${W}×${H}`;
  const load = loadOf(b.placements, step);
  const unit = b.placements.some((p) => p.kg !== undefined && p.kg !== null) ? " kg" : "";
  document.getElementById("load").textContent = load.com === null ? "–" :
    `${+load.mass.toFixed(2)}${unit}, centre of mass (${load.com.map((v) => v.toFixed(1)).join(", ")})`;
  const det = document.getElementById("details");
  det.innerHTML = "";
  if (step > 0) {
    const p = b.placements[step - 1];
    const rows = [["#", step - 1], ["position", p.pos.join(", ")], ["size", p.size.join(" × ")]];
    if (p.item) rows.push(["item", p.item.join(" × ")]);
    if (p.orientation !== undefined) rows.push(["orientation", p.orientation]);
    rows.push(["weight", +weightOf(p).toFixed(3) + (p.kg !== undefined && p.kg !== null ? " kg" : "")]);
    if (fragile(p)) rows.push(["carries at most", p.max_load_kg !== undefined && p.max_load_kg !== null
      ? `${p.max_load_kg} kg` : +p.max_load.toFixed(3)]);
    for (const [k, v] of rows) {
      const tr = det.insertRow(); tr.insertCell().textContent = k; tr.insertCell().textContent = v;
    }
  }
  drawBin("plot", b.bin, b.placements, step, step - 1, "",
          document.getElementById("colour").value);
}

function load(data) {
  bins = data.bins; cur = 0; step = bins[0].placements.length;
  const sel = document.getElementById("bin");
  sel.innerHTML = "";
  bins.forEach((b, i) => { const o = document.createElement("option"); o.value = i;
    o.textContent = `${i} (${pct(b.utilization)}, ${b.placements.length} items)`; sel.add(o); });
  show();
}

document.getElementById("file").addEventListener("change", async (ev) => {
  const f = ev.target.files[0];
  if (!f) return;
  try {
    const text = await f.text();
    const r = await fetch("/api/placements", {method: "POST", body: text,
      headers: {"Content-Type": "text/plain", "X-Filename": f.name}});
    const data = await r.json();
    if (!r.ok) throw new Error(data.detail);
    load(data); say(`${f.name}: ${data.bins.length} bin(s)`);
  } catch (e) { say(e.message, true); }
});
let timer = null;
async function refresh(id, first) {
  try {
    const data = await api("GET", `/api/live/${encodeURIComponent(id)}`);
    const atEnd = !bins.length || step >= bins[cur].placements.length;
    if (first) { load(data); }
    else {  // keep the step the user is looking at, unless they were watching the last box
      bins = data.bins; cur = 0;
      if (atEnd) step = bins[0].placements.length;
      show();
    }
    say(`live pallet ${id}: ${bins[0].placements.length} boxes`);
  } catch (e) { say(e.message, true); if (timer) { clearInterval(timer); timer = null; } }
}
document.getElementById("live").addEventListener("click", async () => {
  const id = document.getElementById("pallet").value.trim();
  if (timer) { clearInterval(timer); timer = null; }
  if (!id) { say("enter a pallet id", true); return; }
  await refresh(id, true);
  if (document.getElementById("follow").checked && bins.length)
    timer = setInterval(() => refresh(id, false), 1000);
});
document.getElementById("file").addEventListener("click", () => {
  if (timer) { clearInterval(timer); timer = null; } });
document.getElementById("bin").addEventListener("change", (ev) => {
  cur = +ev.target.value; step = bins[cur].placements.length; show(); });
document.getElementById("colour").addEventListener("change", () => show());
document.getElementById("first").onclick = () => { step = 0; show(); };
document.getElementById("prev").onclick = () => { step -= 1; show(); };
document.getElementById("next").onclick = () => { step += 1; show(); };
document.getElementById("last").onclick = () => { step = 1e9; show(); };
document.getElementById("slider").oninput = (ev) => { step = +ev.target.value; show(); };
document.addEventListener("keydown", (ev) => {
  if (ev.key === "ArrowRight") { step += 1; show(); }
  if (ev.key === "ArrowLeft") { step -= 1; show(); }
});
