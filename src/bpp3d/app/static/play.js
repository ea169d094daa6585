"use strict";
let game = null, orient = 0, cursor = [0, 0];

function footprint() {
  const it = game.items[0];
  return orient === 0 ? [it[0], it[1]] : [it[1], it[0]];
}

function render() {
  const g = game;
  document.getElementById("board").hidden = false;
  const [L, W] = g.bin;
  const grid = document.getElementById("grid");
  grid.style.gridTemplateColumns = `repeat(${W}, 30px)`;
  grid.innerHTML = "";
  const H = g.bin[2];
  const mask = g.mask[orient];
  for (let x = 0; x < L; x++) {
    for (let y = 0; y < W; y++) {
      const c = document.createElement("div");
      const h = g.heightmap[x][y];
      c.className = "cell" + (!g.done && mask[x][y] ? " feasible" : "");
      c.dataset.x = x; c.dataset.y = y;
      c.id = `cell-${x}-${y}`;
      const shade = Math.round(245 - 170 * h / H);
      c.style.background = `rgb(${shade},${shade},${Math.min(255, shade + 10)})`;
      c.textContent = h;
      c.onclick = () => place(x, y);
      c.onmouseenter = () => { cursor = [x, y]; preview(); };
      grid.appendChild(c);
    }
  }
  preview();
  const it = g.items[0];
  document.getElementById("item").textContent = it ? it.join(" × ") : "–";
  document.getElementById("orient").textContent = orient;
  document.getElementById("next_items").textContent =
    g.items.slice(1).map((v) => v.join("×")).join(", ") || "–";
  document.getElementById("placed").textContent = g.placed;
  document.getElementById("util").textContent = pct(g.utilization);
  document.getElementById("remaining").textContent = g.remaining;
  drawBin("plot", g.bin, g.placements, g.placements.length, g.placements.length - 1);
  if (g.done) finish();
}

function preview() {
  document.querySelectorAll(".cell.preview, .cell.cursor").forEach(
    (c) => c.classList.remove("preview", "cursor"));
  if (!game || game.done || !game.items.length) return;
  const [a, b] = footprint();
  const [x0, y0] = cursor;
  const here = document.getElementById(`cell-${x0}-${y0}`);
  if (here) here.classList.add("cursor");
  if (!game.mask[orient][x0][y0]) return;
  for (let x = x0; x < x0 + a; x++)
    for (let y = y0; y < y0 + b; y++) {
      const c = document.getElementById(`cell-${x}-${y}`);
      if (c) c.classList.add("preview");
    }
}

async function place(x, y) {
  if (!game || game.done) return;
  try {
    game = await api("POST", `/api/games/${game.id}/move`, {o: orient, x: x, y: y});
    say("");
    render();
  } catch (e) { say(e.message, true); }
}

function finish() {
  const r = game.result;
  if (!r) return;
  document.getElementById("result").hidden = false;
  const w = {human: `${game.player} wins`, ai: "The AI wins", even: "Even"}[r.winner];
  document.getElementById("winner").textContent =
    `${w}: ${game.player} ${pct(r.human.utilization)} (${r.human.items} items) vs AI ` +
    `${pct(r.ai.utilization)} (${r.ai.items} items)`;
  drawBin("human_plot", game.bin, game.placements, game.placements.length, -1, game.player);
  drawBin("ai_plot", game.bin, r.ai.placements, r.ai.placements.length, -1, `AI (${game.policy})`);
  document.getElementById("human_score").textContent =
    `${game.player}: ${pct(r.human.utilization)}, ${r.human.items} items`;
  document.getElementById("ai_score").textContent =
    `AI: ${pct(r.ai.utilization)}, ${r.ai.items} items`;
  say(game.remaining > 0 ? "Game over: no feasible placement left for the current item."
                          : "Game over: every item of the sequence is packed.");
}

document.getElementById("start").onclick = async () => {
  const v = (id) => document.getElementById(id).value;
  const body = {player: v("player"), resolution: +v("resolution"), lookahead: +v("lookahead")};
  if (v("length")) body.length = +v("length");
  if (v("seed")) body.seed = +v("seed");
  if (v("policy")) body.policy = v("policy");
  try {
    game = await api("POST", "/api/games", body);
    orient = 0; cursor = [0, 0];
    document.getElementById("result").hidden = true;
    history.replaceState(null, "", `/play?game=${game.id}`);
    say(`game ${game.id}`);
    render();
  } catch (e) { say(e.message, true); }
};
document.getElementById("rotate").onclick = () => { orient = 1 - orient; if (game) render(); };
document.addEventListener("keydown", (ev) => {
  if (!game || game.done || ev.target.tagName === "INPUT") return;
  const [L, W] = game.bin;
  const moves = {ArrowUp: [-1, 0], ArrowDown: [1, 0], ArrowLeft: [0, -1], ArrowRight: [0, 1]};
  if (ev.key in moves) {
    const [dx, dy] = moves[ev.key];
    cursor = [Math.max(0, Math.min(L - 1, cursor[0] + dx)),
              Math.max(0, Math.min(W - 1, cursor[1] + dy))];
    preview(); ev.preventDefault();
  } else if (ev.key === "r") { orient = 1 - orient; render(); }
  else if (ev.key === "Enter" || ev.key === " ") { place(cursor[0], cursor[1]); ev.preventDefault(); }
});
(async () => {  // the AI opponents
  try {
    const p = await api("GET", "/api/policies");
    const sel = document.getElementById("policy");
    for (const name of p.policies) {
      const o = document.createElement("option"); o.value = name; o.textContent = name; sel.add(o);
    }
  } catch (e) { say(e.message, true); }
})();
(async () => {  // resume a game from the address bar
  const id = new URLSearchParams(location.search).get("game");
  if (!id) return;
  try { game = await api("GET", `/api/games/${encodeURIComponent(id)}`); render(); }
  catch (e) { say(e.message, true); }
})();
