"""``bpp3d demo``: the shipped model against the best heuristic (``brf``) and DBLF on RS
sequences, plus a picture of a bin packed by whichever did best; then the 100×100 model
against ``brf`` on the 100×100 test sequences."""

from __future__ import annotations

from pathlib import Path

# Preference order: a trained model once one ships (issue: agent), else the strongest heuristic
# on the RS test set (docs/results/heuristics.md).
BEST_HEURISTIC = "brf"  # the strongest heuristic on the RS test set (docs/results/heuristics.md)
PREFERENCE = ("pretrained:rs-10", BEST_HEURISTIC)


def best_policy() -> str:
    from bpp3d.agents.registry import get_policy

    for name in PREFERENCE:
        try:
            get_policy(name)
            return name
        except ValueError:
            continue
    return "dblf"


def run_demo(episodes: int, out: Path) -> dict:
    from rich.console import Console
    from rich.table import Table

    from bpp3d.core import datasets
    from bpp3d.env.viewer import save_png
    from bpp3d.evaluate import evaluate

    console = Console()
    ss = datasets.test_set("rs", 10)
    best = best_policy()
    rows = {}
    for name in dict.fromkeys((best, BEST_HEURISTIC, "dblf")):  # the model, the best heuristic
        rows[name] = evaluate(name, ss, rule="stacking_tree", episodes=episodes, record=True)
    t = Table(title=f"RS 10×10×10, first {episodes} test sequences, stacking_tree rule")
    for c in ("policy", "utilization", "items", "decision ms (median)"):
        t.add_column(c, justify="right")
    for name, r in rows.items():
        s = r["summary"]
        t.add_row(name, f"{100 * s['utilization_mean']:.1f}%", f"{s['items_mean']:.1f}",
                  f"{s['decision_ms_median']:.3f}")
    console.print(t)
    out.mkdir(parents=True, exist_ok=True)
    best = max(rows, key=lambda k: rows[k]["summary"]["utilization_mean"])
    ep = rows[best]["episodes"][0]
    png = out / "demo_bin.png"
    save_png((10, 10, 10), ep.placements, png,
             title=f"{best}: {100 * ep.utilization:.1f}% with {ep.items} items")
    console.print(f"picture of the first bin packed by {best}: {png}")
    out_rows = {k: v["summary"] for k, v in rows.items()}
    from bpp3d.agents.registry import pretrained_names

    if "pretrained:rs-100" not in pretrained_names():  # the 100×100 model, when one ships,
        return out_rows                                # against brf on the same sequences
    n = min(episodes, 20)
    ss = datasets.test_set("rs", 100)
    t = Table(title=f"RS 100×100×100, first {n} test sequences, stacking_tree rule")
    for c in ("policy", "utilization", "items", "decision ms (median)"):
        t.add_column(c, justify="right")
    for name in ("pretrained:rs-100", BEST_HEURISTIC):
        s = evaluate(name, ss, rule="stacking_tree", episodes=n)["summary"]
        out_rows[f"{name}@100"] = s
        t.add_row(name, f"{100 * s['utilization_mean']:.1f}%", f"{s['items_mean']:.1f}",
                  f"{s['decision_ms_median']:.3f}")
    console.print(t)
    return out_rows
