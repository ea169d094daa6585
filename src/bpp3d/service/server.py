"""The planning terminal (section 4.1): an asyncio TCP server speaking newline-delimited JSON.

:class:`PlanningService` is the protocol without a transport (``handle(dict) -> dict``);
:func:`serve` puts it on a socket. One event loop serves every client and pallet; requests
of one connection are answered in order. The protocol is documented in docs/protocol.md.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import ipaddress
import json
import math
import sys

from bpp3d._version import __version__
from bpp3d.service.journal import Journal, JournalError
from bpp3d.service.pallet import (Pallet, PalletError, PalletSpec, _vec3, check_kg,
                                  fine_factor, limit_options, parse_limits)
from bpp3d.stability.rules import TREE_MARGIN, StackingTreeRule

MAX_LINE = 64 * 1024          # bytes per request line, newline excluded
MAX_ID = 128                  # characters of a pallet id
EDGE_CM = 10.0 * TREE_MARGIN  # the stacking tree's hull margin as a length (on 10 cm cells)
MAX_CORRECTIONS = 3           # corrections the service issues for one box (0: none)
MAX_PALLETS_PLAN = 16         # pallets one plan may choose among
PLAN_CHOICES = ("first_fit", "best_fit")  # how a plan over several pallets picks one
PLAN_ON = ("auto", "grid", "fine", "lattice")  # where a plan is made (docs/protocol.md)
OPS = ("hello", "open", "plan", "place", "status", "close", "list")


def _error(code: str, message: str, req=None) -> dict:
    out = {"ok": False, "code": code, "error": message}
    if isinstance(req, dict) and "id" in req:
        out["id"] = req["id"]
    return out


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class PlanningService:
    """Pallets, their journal, one policy and one stability rule shared by all of them.

    ``search``: a :class:`~bpp3d.search.lookahead.SearchConfig` for requests with k > 1
    visible items (None: the policy sees only the first item). ``edge_cm``: the stacking
    tree's hull margin as a length (see :meth:`rules_for`).
    """

    def __init__(self, policy: str = "bph", stability: str = "stacking_tree",
                 journal: str | None = None, token: str | None = None, search=None,
                 tol_cm: float = 1.0, support: str = "levels", edge_cm: float = EDGE_CM,
                 max_corrections: int = MAX_CORRECTIONS, drift_cm: float = 0.0,
                 plan_on: str = "auto"):
        from bpp3d.agents.registry import get_policy
        from bpp3d.stability.rules import get_rule

        self.policy_name = policy
        self.policy = get_policy(policy)
        self.rule_name = stability
        self.rule = get_rule(stability)
        self.token = token
        if not (tol_cm >= 0 and math.isfinite(tol_cm)):
            raise ValueError(f"tol_cm must be ≥ 0, got {tol_cm}")
        self.tol_cm = float(tol_cm)
        if not (edge_cm >= 0 and math.isfinite(edge_cm)):
            raise ValueError(f"edge_cm must be ≥ 0, got {edge_cm}")
        self.edge_cm = float(edge_cm)
        if support not in ("levels", "rounded"):
            raise ValueError(f"unknown support model {support!r}; choose levels or rounded")
        self.support = support
        self.search_cfg = search
        if isinstance(max_corrections, bool) or not isinstance(max_corrections, int) \
                or max_corrections < 0:
            raise ValueError(f"max_corrections must be an integer ≥ 0, got {max_corrections!r}")
        self.max_corrections = max_corrections
        if not (drift_cm >= 0 and math.isfinite(drift_cm)):
            raise ValueError(f"drift_cm must be ≥ 0, got {drift_cm}")
        self.drift_cm = float(drift_cm)
        if plan_on not in PLAN_ON:
            raise ValueError(f"plan_on must be one of {', '.join(PLAN_ON)}, got {plan_on!r}")
        self.plan_on = plan_on
        self._per_cell: dict[tuple, tuple] = {}  # (cell_cm, drift, pallet limits) -> rules
        self.pallets: dict[str, Pallet] = {}
        self.journal = Journal(journal) if journal else None
        self.resumed = 0
        if self.journal is not None:
            for spec, boxes, tries, pending in self.journal.open_pallets():
                p = Pallet(spec)
                for b in boxes:
                    p.apply(b)
                p.tries, p.pending = tries, pending
                self.pallets[spec.pallet] = p
                self.resumed += 1
        model = getattr(self.policy, "model", None)
        self.policy_grid = None if model is None else (model.cfg.L, model.cfg.W, model.cfg.H)
        # a lookahead judged by an after-state network plans that network's grid (multiples)
        self._after = getattr(self.policy, "after", None) if model is None else None
        if self._after is not None:
            c = self._after.cfg
            self.policy_grid = (c.L, c.W, c.H)
        if model is not None or self._after is not None:  # small forward passes: intra-op
            import torch  # threads only contend with the event loop and the other clients

            torch.set_num_threads(1)

    def _plays(self, grid) -> bool:
        """A model plans its own grid or integer multiples of it (on its coarse lattice)."""
        if self.policy_grid is None:
            return True
        try:
            (self.policy if self._after is None else self._after).factor(tuple(grid))
            return True
        except ValueError:
            return False

    def rules_for(self, cell_cm: float, drift: bool = True, spec=None) -> tuple:
        """(rule, search) for a grid of ``cell_cm`` cells. The stacking tree's hull margin is
        a length, ``edge_cm`` (default 6 mm: a carton's 5 mm rounded edge and 1 mm for the
        drop, 0.06 cell at 10 cm), so unless the rule name sets it, it is scaled to the grid:
        0.6 cell at 1 cm. So is ``drift_cm``, the drift-robust feasibility of the planning
        rule (``drift=False``: the rule without it, for verdicts on poses already reached);
        without corrections (``max_corrections=0``) it counts the drifts that land the box at
        another height too (``landing=1``), since no correction will put such a box back.
        ``spec``: a pallet whose limits (``open``'s ``limits``) become the rule's options."""
        from bpp3d.stability.rules import get_rule

        limits = None if spec is None else spec.limits
        key = (float(cell_cm), bool(drift), limits)
        if key not in self._per_cell:
            rule = self.rule
            if isinstance(rule, StackingTreeRule):
                opts = [] if spec is None else limit_options(spec, key[0])
                if "margin=" not in self.rule_name:
                    opts.append(f"margin={self.edge_cm / key[0]:.6g}")
                if drift and self.drift_cm > 0 and "drift=" not in self.rule_name:
                    opts.append(f"drift={self.drift_cm / key[0]:.6g}")
                    if not self.max_corrections and "landing=" not in self.rule_name:
                        opts.append("landing=1")  # nobody re-places a box that lands high
                if not drift and rule.drift > 0:
                    opts.append("drift=0")
                if opts:
                    sep = "," if ":" in self.rule_name else ":"
                    rule = get_rule(f"{self.rule_name}{sep}{','.join(opts)}")
            search = None
            if self.search_cfg is not None:
                from bpp3d.search.lookahead import Planner

                # a +critic policy decides one-item requests; its network places the
                # virtual orders of k > 1 and values their end states
                base = self.policy.base if hasattr(self.policy, "plan") else self.policy
                search = (Planner.from_config(base, rule, self.search_cfg), self.search_cfg)
            self._per_cell[key] = (rule, search)
        return self._per_cell[key]

    # -- entry points ------------------------------------------------------------------------
    def handle_line(self, line: bytes) -> dict:
        if len(line) > MAX_LINE:
            return _error("too_long", f"request line over {MAX_LINE // 1024} KiB")
        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            return _error("bad_json", f"not JSON: {e}")
        return self.handle(req)

    def handle(self, req) -> dict:
        if not isinstance(req, dict):
            return _error("bad_request", "a request must be a JSON object")
        if self.token is not None and not (isinstance(req.get("token"), str) and
                                           hmac.compare_digest(req["token"], self.token)):
            return _error("unauthorized", "missing or wrong token", req)
        op = req.get("op")
        if op not in OPS:
            return _error("unknown_op", f"unknown op {op!r}; choose from {', '.join(OPS)}", req)
        try:
            out = getattr(self, "op_" + op)(req)
        except PalletError as e:
            return {**_error(e.code, str(e), req), **e.extra}
        except JournalError as e:
            return _error("journal", str(e), req)
        except Exception as e:  # a bug must not take the server down: report it, go on
            print(f"bpp3d serve: internal error on {op}: {type(e).__name__}: {e}",
                  file=sys.stderr)
            return _error("internal", f"{type(e).__name__}: {e}", req)
        out = {"ok": True, **out}
        if "id" in req:
            out["id"] = req["id"]
        return out

    # -- ops ---------------------------------------------------------------------------------
    def _pallet(self, req) -> Pallet:
        pid = req.get("pallet")
        if not isinstance(pid, str) or not pid:
            raise PalletError("bad_request", "pallet must be a non-empty string")
        if pid not in self.pallets:
            raise PalletError("no_pallet", f"no open pallet {pid!r}")
        return self.pallets[pid]

    def op_hello(self, req) -> dict:
        return {"service": "bpp3d", "version": __version__, "policy": self.policy_name,
                "stability": self.rule_name, "pallets": len(self.pallets),
                "lookahead": self.search_cfg is not None, "support": self.support,
                "corrections": self.max_corrections, "plan_on": self.plan_on,
                "drift_tolerance_cm": self.drift_cm,
                "grid": list(self.policy_grid) if self.policy_grid else None}

    def op_list(self, req) -> dict:
        return {"pallets": sorted(self.pallets)}

    def op_open(self, req) -> dict:
        pid = req.get("pallet")
        if not isinstance(pid, str) or not pid or len(pid) > MAX_ID:
            raise PalletError("bad_request", f"pallet must be a string of 1 to {MAX_ID} "
                              "characters")
        if pid in self.pallets:
            raise PalletError("exists", f"pallet {pid!r} is already open")
        bin_cm = _vec3(req.get("bin_cm"), "bin_cm")
        cell = req.get("cell_cm")
        if isinstance(cell, bool) or not isinstance(cell, (int, float)):
            raise PalletError("bad_request", f"cell_cm must be a number, got {cell!r}")
        pose = req.get("pose", {})
        if not isinstance(pose, dict):
            raise PalletError("bad_request", "pose must be an object "
                              "{\"origin_cm\": [x, y, z], \"yaw_deg\": a}")
        origin = _vec3(pose.get("origin_cm", [0, 0, 0]), "pose.origin_cm")
        yaw = pose.get("yaw_deg", 0.0)
        if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not math.isfinite(yaw):
            raise PalletError("bad_request", f"pose.yaw_deg must be a number, got {yaw!r}")
        limits = parse_limits(req.get("limits"))
        if any(v is not None for v in limits.values()) and \
                not isinstance(self.rule, StackingTreeRule):
            raise PalletError("bad_request", f"pallet limits need a stacking_tree rule, not "
                              f"{self.rule_name!r}")
        spec = PalletSpec(pid, bin_cm, float(cell), self.tol_cm, origin, float(yaw),
                          self.support, **limits)
        grid = spec.grid()
        named = spec.cell_cm
        if self.plan_on == "lattice":  # plan on the fine twin's lattice, under the named cells
            k = fine_factor(grid, spec.cell_cm)
            if k > 1:
                spec = dataclasses.replace(spec, cell_cm=spec.cell_cm / k)
                grid = spec.grid()
        if not self._plays(grid):
            raise PalletError("bad_request", f"policy {self.policy_name!r} plans "
                              f"{'×'.join(map(str, self.policy_grid))} grids or integer "
                              f"multiples of them; this pallet is "
                              f"{'×'.join(map(str, grid))} cells")
        p = Pallet(spec)
        if self.journal is not None:
            self.journal.open(spec)
        self.pallets[pid] = p
        out = {"pallet": pid, "grid": list(grid), "cell_cm": spec.cell_cm}
        if spec.cell_cm != named:
            out["named_cell_cm"] = named
        if any(v is not None for v in spec.limits):
            out["limits"] = {k: v for k, v in spec.to_dict().items()
                             if k in ("max_kg", "max_height_cm", "com_cm")}
        return out

    def op_plan(self, req) -> dict:
        if "pallets" in req:
            return self._plan_many(req)
        return {"pallet": self._pallet(req).spec.pallet, **self._plan_on(self._pallet(req), req)}

    def _plan_many(self, req) -> dict:
        """``plan`` over several open pallets (``pallets``, in the client's order): the box
        goes to the first that takes it (``pallet_choice`` ``first_fit``, the default) or to
        the one left fullest, the volume the box traps under itself counted as lost
        (``best_fit``, :func:`bpp3d.search.pallets.fit_key`, for any policy). When none takes
        it the ``no_fit`` error names the pallet to close, the one with the least room left
        above its height map (``close``; :func:`bpp3d.env.pallets.close_key`)."""
        from bpp3d.env.pallets import close_key
        from bpp3d.search.pallets import fit_key

        if "pallet" in req:
            raise PalletError("bad_request", "give pallet or pallets, not both")
        ids = req["pallets"]
        if (not isinstance(ids, list) or not 1 <= len(ids) <= MAX_PALLETS_PLAN
                or not all(isinstance(i, str) and i for i in ids)):
            raise PalletError("bad_request", f"pallets must be a list of 1 to "
                              f"{MAX_PALLETS_PLAN} pallet ids")
        if len(set(ids)) != len(ids):
            raise PalletError("bad_request", "pallets names a pallet twice")
        choice = req.get("pallet_choice", "first_fit")
        if choice not in PLAN_CHOICES:
            raise PalletError("bad_request", f"pallet_choice must be one of "
                              f"{', '.join(PLAN_CHOICES)}, got {choice!r}")
        pallets = [self._pallet({"pallet": i}) for i in ids]
        best = None
        for p in pallets:
            before = p.planned
            try:
                out = self._plan_on(p, req)
            except PalletError as e:
                if e.code != "no_fit":
                    raise
                continue
            key = fit_key(p.bin, p.item_cells(req["items_cm"][0]), out["orientation"],
                          *out["cell"], out["z_cell"]) if choice == "best_fit" else 0.0
            if best is None or key < best[0]:
                if best is not None:  # the plan not taken leaves no target behind
                    best[1].planned = best[3]
                best = (key, p, out, before)
            else:
                p.planned = before
            if choice == "first_fit":
                break
        if best is None:
            close = max(pallets, key=lambda q: close_key(q.bin, "space"))
            raise PalletError("no_fit", f"item {req['items_cm'][0]} cm has no stable "
                              f"placement left on any of pallets {', '.join(ids)}",
                              {"close": close.spec.pallet})
        _, p, out, _ = best
        return {"pallet": p.spec.pallet, "pallet_choice": choice, **out}

    def _plan_on(self, p: Pallet, req) -> dict:
        """One pallet's plan for ``req`` (``items_cm``, ``items_kg``, ``time_budget_ms``)."""
        if not self._plays(p.bin.size):  # a resumed pallet
            raise PalletError("bad_request", f"policy {self.policy_name!r} plans "
                              f"{'×'.join(map(str, self.policy_grid))} grids or integer "
                              f"multiples of them; pallet "
                              f"{p.spec.pallet!r} is {'×'.join(map(str, p.bin.size))} cells")
        seed = len(p.boxes)  # the search's seed: the same requests get the same plans
        rule, search = self.rules_for(p.c, spec=p.spec)
        budget = req.get("time_budget_ms")
        if budget is not None:
            if (isinstance(budget, bool) or not isinstance(budget, (int, float))
                    or not math.isfinite(budget) or not 0 <= budget <= 60_000):
                raise PalletError("bad_request", "time_budget_ms must be a number of "
                                  f"milliseconds in [0, 60000], got {budget!r}")
            if search is not None:
                search = (search[0], dataclasses.replace(search[1], time_budget=budget / 1e3))
        kgs = req.get("items_kg")
        if kgs is not None and (not isinstance(kgs, list) or not isinstance(
                req.get("items_cm"), list) or len(kgs) != len(req["items_cm"])):
            raise PalletError("bad_request", "items_kg must be a list of weights (kg or null), "
                              "one for each of items_cm")
        kgs = [check_kg(k, f"items_kg[{i}]: kg") for i, k in enumerate(kgs or [])]
        fine_rule, fine = self._fine(p)
        return p.plan(req.get("items_cm"), self.policy, rule, search, seed, fine_rule,
                      fine_mask=fine, kg=kgs[0] if kgs else None)

    def op_place(self, req) -> dict:
        """The robot's report. An unstable pose (the rule's verdict on it, the whole stack
        included) is kept — the box is there — and answered with a ``correction``: the pose to
        re-place it at, up to ``max_corrections`` times a box; the robot's re-placement comes
        back as ``place`` with ``"replace": true`` and the same ``seq`` (docs/protocol.md)."""
        p = self._pallet(req)
        seq = req.get("seq")
        if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int)):
            raise PalletError("bad_request", f"seq must be an integer, got {seq!r}")
        replace = req.get("replace", False)
        if not isinstance(replace, bool):
            raise PalletError("bad_request", f"replace must be true or false, got {replace!r}")
        box = p.parse_box(req.get("item_cm"), req.get("pos_cm"), req.get("orientation"),
                          req.get("kg"), req.get("max_load_kg"))
        n = len(p.boxes)
        if seq is not None and 0 <= seq < n and p.boxes[seq] == box:  # a retried request
            out = {"pallet": p.spec.pallet, "seq": seq, "duplicate": True,
                   "items": n, "utilization": round(p.utilization, 6)}
            if seq == n - 1 and p.pending is not None:
                out["correction"] = p.pending
            return out
        if replace:
            if seq is None or seq != n - 1 or p.pending is None:
                raise PalletError("no_correction", f"replace of box {seq} but pallet "
                                  f"{p.spec.pallet!r} has no correction pending for it")
            return self._replace(p, box, seq)
        if seq is not None and seq != n:
            raise PalletError("seq_mismatch", f"seq {seq} but pallet {p.spec.pallet!r} "
                              f"holds {n} boxes")
        rule = self.rules_for(p.c, spec=p.spec)[0]
        try:
            p.check_place(box)
        except PalletError as e:  # the box is not where the twin can take it: put it back
            target = p.correction_target(box, self.policy, rule, n, *self._fine(p)) \
                if self.max_corrections else None
            if target is not None:
                e.extra["correction"] = {"seq": n, "try": 0, **target, "reason": e.code}
            raise
        stable = p.stable(box, self.rules_for(p.fine_cm, drift=False, spec=p.spec)[0])
        correction = self._correction(p, box, rule, n, stable, 1)
        if self.journal is not None:  # before the state and the reply
            self.journal.place(p.spec.pallet, n, box, 1 if correction else 0, correction)
        p.apply(box)
        p.tries, p.pending = (1, correction) if correction else (0, None)
        return self._placed(p, n, stable, correction)

    def _fine(self, p: Pallet) -> tuple:
        """(rule on the fine twin's cells, whether the plan's mask comes from it): with
        ``plan_on="fine"`` the planning rule itself there, drift tolerance included; else the
        plain rule that vetoes the grid's picks."""
        fine = self.plan_on == "fine" or (self.plan_on != "grid" and p.fine_cm < p.c)
        return self.rules_for(p.fine_cm, drift=fine, spec=p.spec)[0], fine

    def _correction(self, p: Pallet, box, rule, seq: int, stable: bool, k: int):
        """The ``k``-th correction for an unstable box ``seq`` (None: stable, or no more)."""
        if stable or k > self.max_corrections:
            return None
        target = p.correction_target(box, self.policy, rule, seq, *self._fine(p))
        return None if target is None else {"seq": seq, "try": k, **target,
                                            "reason": "unstable"}

    def _replace(self, p: Pallet, box, seq: int) -> dict:
        """Box ``seq`` re-placed after a correction: it replaces the reported pose."""
        old, tries, pending = p.boxes[-1], p.tries, p.pending
        p.withdraw_last()
        rule = self.rules_for(p.c, spec=p.spec)[0]
        try:
            p.check_place(box)
            stable = p.stable(box, self.rules_for(p.fine_cm, drift=False, spec=p.spec)[0])
            correction = self._correction(p, box, rule, seq, stable, tries + 1)
            if self.journal is not None:
                self.journal.place(p.spec.pallet, seq, box, tries + bool(correction),
                                   correction, replace=True)
        except Exception as e:
            p.apply(old)  # the twin as it was: the old pose stands until a good report
            p.tries, p.pending = tries, pending
            if isinstance(e, PalletError):
                e.extra.setdefault("correction", pending)  # still the one to carry out
            raise
        p.apply(box)
        p.tries, p.pending = (tries + 1, correction) if correction else (tries, None)
        return self._placed(p, seq, stable, correction)

    def _placed(self, p: Pallet, seq: int, stable: bool, correction) -> dict:
        out = {"pallet": p.spec.pallet, "seq": seq, "stable": stable, "items": len(p.boxes),
               "utilization": round(p.utilization, 6), "corrections": p.tries}
        if correction is not None:
            out["correction"] = correction
        return out

    def op_status(self, req) -> dict:
        return self._pallet(req).status()

    def op_close(self, req) -> dict:
        p = self._pallet(req)
        if self.journal is not None:
            self.journal.close(p.spec.pallet)
        del self.pallets[p.spec.pallet]
        st = p.status()
        st.pop("boxes")
        return st

    def warm_up(self) -> None:
        """Compile the numba kernels and load caches on a scratch pallet, so that the first
        client's first decision is not a ~0.5 s outlier: first the rule's kernels, every
        path (:func:`bpp3d.stability.rules.warm_up`), then three plans."""
        from bpp3d.stability.rules import warm_up as warm_rule

        for drift in (True, False):  # the planning rule, and the verdicts' one
            warm_rule(self.rules_for(1.0, drift=drift)[0])
        L, W, H = self.policy_grid or (10, 10, 10)
        p = Pallet(PalletSpec("__warm_up__", (float(L), float(W), float(H)), 1.0, self.tol_cm))
        items = [[max(1, L // 5), max(1, W // 4), max(1, H // 5)]] * 2
        for _ in range(3):
            r = p.plan(items, self.policy, *self.rules_for(1.0))
            p.apply(p.validate_place(items[0], r["pos_cm"], r["orientation"]))

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close_db()


async def _client(service: PlanningService, reader: asyncio.StreamReader,
                  writer: asyncio.StreamWriter) -> None:
    buf = bytearray()
    discarding = False  # inside a line that went over the limit: drop it up to its newline

    def reply(obj) -> None:
        writer.write(json.dumps(obj, separators=(",", ":")).encode() + b"\n")

    try:
        while True:
            chunk = await reader.read(65536)
            if not chunk:
                break
            buf += chunk
            while True:
                i = buf.find(b"\n")
                if i < 0:
                    if len(buf) > MAX_LINE:
                        if not discarding:
                            reply(_error("too_long", f"request line over {MAX_LINE // 1024} "
                                                     "KiB"))
                            discarding = True
                        buf.clear()
                    break
                line = bytes(buf[:i])
                del buf[:i + 1]
                if discarding:
                    discarding = False
                    continue
                if line.strip():
                    reply(service.handle_line(line))
            await writer.drain()
    except (ConnectionError, asyncio.IncompleteReadError):
        pass
    except asyncio.CancelledError:
        # the server is stopping (SIGINT/SIGTERM) with this client still connected: end the
        # handler quietly. Re-raised, Python 3.11's stream callback logs it as a traceback.
        pass
    finally:
        writer.close()


async def serve(service: PlanningService, host: str = "127.0.0.1", port: int = 7755,
                ready=None) -> None:
    """Serve until cancelled or SIGINT/SIGTERM. ``ready(port)`` is called once listening."""
    import signal

    server = await asyncio.start_server(lambda r, w: _client(service, r, w), host, port,
                                        limit=MAX_LINE + 2)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    if ready is not None:
        ready(server.sockets[0].getsockname()[1])
    async with server:
        await stop.wait()
