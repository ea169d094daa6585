"""First-plan latency of a cold `bpp3d serve` (docs/results/cell.md): start time, first plans.

    python scripts/first_plan.py [--bpp3d PATH] [--policy pretrained:rs-10] [--plans 5]

Starts ``bpp3d serve --port 0`` with an empty numba cache (a fresh ``NUMBA_CACHE_DIR``, as on
a fresh install), measures the seconds until it listens, then opens a 1 m pallet of 10 cm cells
and times the first plans' round trips. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bpp3d", default=shutil.which("bpp3d") or "bpp3d")
    ap.add_argument("--policy", default="pretrained:rs-10")
    ap.add_argument("--plans", type=int, default=5)
    args = ap.parse_args()
    cache = tempfile.mkdtemp(prefix="numba-cold-")
    env = {**os.environ, "NUMBA_CACHE_DIR": cache}
    t0 = time.perf_counter()
    proc = subprocess.Popen([args.bpp3d, "serve", "--port", "0", "--policy", args.policy],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        start_s = time.perf_counter() - t0
        if not line.startswith("listening"):
            print(f"error: serve did not start: {line!r} {proc.stderr.read()}", file=sys.stderr)
            return 1
        port = int(line.split()[1])
        with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
            f = s.makefile("rw")

            def call(msg):
                f.write(json.dumps(msg) + "\n")
                f.flush()
                r = json.loads(f.readline())
                if not r.get("ok"):
                    raise RuntimeError(r)
                return r

            call({"op": "open", "pallet": "p", "bin_cm": [100, 100, 100], "cell_cm": 10})
            rtts, decisions = [], []
            for _ in range(args.plans):
                t = time.perf_counter()
                r = call({"op": "plan", "pallet": "p", "items_cm": [[30, 20, 20]]})
                rtts.append(1000 * (time.perf_counter() - t))
                decisions.append(r["decision_ms"])
                call({"op": "place", "pallet": "p", "item_cm": [30, 20, 20],
                      "pos_cm": r["pos_cm"], "orientation": r["orientation"]})
        print(json.dumps({"policy": args.policy, "start_to_listening_s": round(start_s, 2),
                          "first_plan_rtt_ms": round(rtts[0], 2),
                          "max_plan_rtt_ms": round(max(rtts), 2),
                          "decision_ms": [round(d, 2) for d in decisions]}))
        return 0
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        shutil.rmtree(cache, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
