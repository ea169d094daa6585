#!/usr/bin/env python3
"""Regenerates the paired differences (± SE) in docs/results/agent.md and lookahead.md.

Paired comparison of two `bpp3d evaluate --json` runs on the same sequences.

Usage: scripts/paired.py A.json B.json [C.json ...]   (each against the first)
A run split in chunks is its files joined by commas: A.c0.json,A.c1.json.

Prints each run's mean utilization, and the mean per-sequence difference to the first run
with its standard error and how many sequences went up / down / stayed. The runs must cover
the same sequences (same dataset and bin; the JSON's ``utilization_per_episode``); a
shorter run is compared on the first sequences it covers.
"""

import json
import math
import sys


def load(spec):
    """A run: one JSON file, or chunks of one (``A.c0.json,A.c1.json``) pooled in order."""
    runs = []
    for path in spec.split(","):
        try:
            with open(path) as f:
                s = json.load(f)
            runs.append((s, s["utilization_per_episode"]))
        except (OSError, ValueError, KeyError) as e:
            sys.exit(f"error: {path}: cannot read per-episode utilization "
                     f"({e.__class__.__name__})")
    s = dict(runs[0][0], dataset=[r[0].get("dataset") for r in runs],
             bin=[r[0].get("bin") for r in runs])
    if len(runs) > 1:
        s["decision_ms_median"] = max(r[0].get("decision_ms_median", 0) for r in runs)
    return s, [u for r in runs for u in r[1]]


def main(argv) -> int:
    if len(argv) < 2:
        sys.exit(__doc__.strip().splitlines()[2])
    base_s, base = load(argv[0])
    print(f"{argv[0]}: {100 * sum(base) / len(base):.2f}% over {len(base)} sequences, "
          f"decision {base_s.get('decision_ms_median', float('nan')):.0f} ms median")
    for p in argv[1:]:
        s, u = load(p)
        if s.get("dataset") != base_s.get("dataset") or s.get("bin") != base_s.get("bin"):
            sys.exit(f"error: {p} is not on the sequences of {argv[0]}")
        n = min(len(u), len(base))  # episodes are the set's first n sequences, in order
        d = [b - a for a, b in zip(base[:n], u[:n])]
        mean = sum(d) / n
        sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1)) if n > 1 else float("nan")
        up, down = sum(x > 1e-9 for x in d), sum(x < -1e-9 for x in d)
        print(f"{p}: {100 * sum(u[:n]) / n:.2f}% (first run: {100 * sum(base[:n]) / n:.2f}%) "
              f"on the first {n} sequences, decision "
              f"{s.get('decision_ms_median', float('nan')):.0f} ms median"
              f"{' (its chunks’ largest)' if ',' in p else ''}; difference "
              f"{100 * mean:+.2f} ± {100 * sd / math.sqrt(n):.2f} points (SE), "
              f"{up} up / {down} down / {n - up - down} same")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
