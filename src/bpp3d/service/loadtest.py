"""Load test of the planning service (``bpp3d bench-service``).

Starts ``bpp3d serve`` in its own process (with a journal in a temporary folder, as in
production), then ``clients`` threads each pack RS pallets through it — plan, place, and a
new pallet when one is full — for ``seconds``. A decision is one ``plan`` round trip. The
baseline, measured in the same run: the same decisions answered in-process by
:class:`~bpp3d.service.server.PlanningService` (no socket, no JSON), i.e. the planner's own
cost; the ratio is what the transport and the shared event loop add.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _items(resolution: int, seed: int):
    """An endless stream of RS boxes in cm on a 100 cm pallet."""
    from bpp3d.core import datasets

    rng = np.random.default_rng(seed)
    while True:
        ss = datasets.generate("rs", 1, (100, 100, 100), int(rng.integers(1 << 31)))
        for it in ss.sequences[0]:
            yield [float(v) for v in it]


def _client_loop(port, resolution, seed, stop, lat, counts, errors, token=None):
    from bpp3d.service.client import ServiceClient, ServiceError

    cell = 100.0 / resolution
    n_pallet = 0
    with ServiceClient("127.0.0.1", port, token) as c:
        pid = None
        for item in _items(resolution, seed):
            if stop.is_set():
                break
            if pid is None:
                pid = f"load-{seed}-{n_pallet}"
                n_pallet += 1
                c.call("open", pallet=pid, bin_cm=[100, 100, 100], cell_cm=cell)
            t0 = time.perf_counter()
            r = c.request({"op": "plan", "pallet": pid, "items_cm": [item]})
            dt = (time.perf_counter() - t0) * 1e3
            if not r["ok"]:
                if r.get("code") != "no_fit":
                    errors.append(r)
                c.call("close", pallet=pid)
                pid = None
                continue
            lat.append(dt)
            counts[0] += 1
            try:
                c.call("place", pallet=pid, item_cm=item, pos_cm=r["pos_cm"],
                       orientation=r["orientation"])
            except ServiceError as e:
                errors.append({"error": str(e)})
        if pid is not None:
            c.call("close", pallet=pid)


def _baseline(policy: str, resolution: int, decisions: int, seed: int = 123,
              stability: str = "stacking_tree") -> list[float]:
    """In-process decision times (ms): PlanningService.handle on dicts, same item stream."""
    from bpp3d.service.server import PlanningService

    svc = PlanningService(policy, stability)
    svc.warm_up()
    cell = 100.0 / resolution
    out, n, pid = [], 0, None
    for item in _items(resolution, seed):
        if len(out) >= decisions:
            break
        if pid is None:
            pid = f"b{n}"
            n += 1
            svc.handle({"op": "open", "pallet": pid, "bin_cm": [100] * 3, "cell_cm": cell})
        t0 = time.perf_counter()
        r = svc.handle({"op": "plan", "pallet": pid, "items_cm": [item]})
        dt = (time.perf_counter() - t0) * 1e3
        if not r["ok"]:
            svc.handle({"op": "close", "pallet": pid})
            pid = None
            continue
        out.append(dt)
        svc.handle({"op": "place", "pallet": pid, "item_cm": item, "pos_cm": r["pos_cm"],
                    "orientation": r["orientation"]})
    return out


def run(policy: str = "bph", resolution: int = 10, clients: int = 20, seconds: float = 10.0,
        journal: bool = True, baseline_decisions: int = 300,
        stability: str = "stacking_tree") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        args = [sys.executable, "-m", "bpp3d.cli", "serve", "--port", "0", "--policy", policy,
                "--stability", stability]
        if journal:
            args += ["--journal", str(Path(tmp) / "journal.db")]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stdout.readline()
            if not line.startswith("listening"):
                raise RuntimeError(f"server did not start: {proc.stderr.read().strip()}")
            port = int(line.split()[1])
            stop = threading.Event()
            lats = [[] for _ in range(clients)]
            counts = [[0] for _ in range(clients)]
            errors: list = []
            threads = [threading.Thread(target=_client_loop, args=(port, resolution, 1000 + i,
                                                                   stop, lats[i], counts[i],
                                                                   errors))
                       for i in range(clients)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            time.sleep(seconds)
            stop.set()
            for t in threads:
                t.join(60)
            wall = time.perf_counter() - t0
        finally:
            proc.terminate()
            proc.wait(30)
    lat = np.concatenate([np.asarray(v) for v in lats if v]) if any(lats) else np.zeros(0)
    base = np.asarray(_baseline(policy, resolution, baseline_decisions, stability=stability))
    n = int(sum(c[0] for c in counts))
    return {
        "policy": policy, "resolution": resolution, "clients": clients, "seconds": wall,
        "journal": journal, "decisions": n, "decisions_per_s": n / wall,
        "latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                       "max": float(lat.max())} if len(lat) else None,
        "baseline_in_process_ms": {"median": float(np.median(base)),
                                   "p99": float(np.percentile(base, 99))},
        "latency_over_baseline_median": (float(np.median(lat) / np.median(base))
                                         if len(lat) else None),
        "errors": errors[:5], "error_count": len(errors),
    }
