"""Paired differences between the runs of one ``bpp3d pallets --json`` file (the same
streams in every run): pallets used and the full pallets' utilization per stream, each run
against the run ``--base`` names (N,choice,close), mean ± SE over the streams.

    PYTHONPATH=src .venv/bin/python scripts/pallets_paired.py br.json --base 4,first_fit,fullest
"""
import argparse
import json

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="+")
    ap.add_argument("--base", required=True, help="N,choice,close of the baseline run")
    a = ap.parse_args()
    runs = []
    for f in a.files:
        d = json.load(open(f))
        runs += d.get("runs", [d])
    n, choice, close = a.base.split(",")
    key = (int(n), choice, close)
    base = [r for r in runs if (r["pallets"], r["pallet_choice"], r["close"]) == key]
    if not base:
        raise SystemExit(f"no run {a.base} in {', '.join(a.files)}")
    b = base[0]
    for r in runs:
        if r is b or r["pallets"] != b["pallets"]:
            continue
        du = np.array(r["pallets_used"], float) - np.array(b["pallets_used"], float)
        df = 100 * (np.array(r["utilization_full_streams"], float)
                    - np.array(b["utilization_full_streams"], float))
        se = lambda d: d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else 0.0  # noqa: E731
        print(f"N={r['pallets']} {r['pallet_choice']:>15} {r['close']:>8} − {choice} {close}: "
              f"pallets used {du.mean():+.2f} ± {se(du):.2f}, full util. {df.mean():+.2f} ± "
              f"{se(df):.2f} points ({len(du)} streams; fewer {int((du < 0).sum())}, more "
              f"{int((du > 0).sum())})")


if __name__ == "__main__":
    main()
