"use strict";
(async () => {
  try {
    const s = await api("GET", "/api/stats");
    document.getElementById("outcomes").textContent =
      `${s.games} games: AI wins ${s.ai_wins}, human wins ${s.human_wins}, evens ${s.evens}`;
    Plotly.newPlot("bars", [{type: "bar", x: ["AI wins", "human wins", "evens"],
      y: [s.ai_wins, s.human_wins, s.evens], marker: {color: ["#4e79a7", "#f28e2b", "#bab0ac"]}}],
      {title: {text: "outcomes"}, margin: {t: 40}}, {displaylogo: false});
    const pc = (v) => v.map((u) => 100 * u);
    Plotly.newPlot("hist", [
      {type: "histogram", x: pc(s.human_utilization), name: "human", opacity: 0.6,
       xbins: {start: 0, end: 100, size: 5}},
      {type: "histogram", x: pc(s.ai_utilization), name: "AI", opacity: 0.6,
       xbins: {start: 0, end: 100, size: 5}}],
      {barmode: "overlay", title: {text: "utilization (%) per game"}, margin: {t: 40},
       xaxis: {title: {text: "utilization %"}, range: [0, 100]}, yaxis: {title: {text: "games"}}},
      {displaylogo: false});
  } catch (e) { say(e.message, true); }
})();
