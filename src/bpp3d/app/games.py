"""The human-vs-AI packing game (section 5.6): a person packs an RS sequence move by move
under the feasibility mask; when no move is left, an AI policy packs the same sequence.
Games live in SQLite; a game in progress is rebuilt from its stored moves after a restart.
"""

from __future__ import annotations

import functools
import json
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from bpp3d.env.env import OnlineBPPEnv

SCHEMA = """
CREATE TABLE IF NOT EXISTS games (
    id TEXT PRIMARY KEY,
    player TEXT NOT NULL,
    resolution INTEGER NOT NULL,
    lookahead INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    policy TEXT NOT NULL,
    sequence TEXT NOT NULL,
    moves TEXT NOT NULL,
    created REAL NOT NULL,
    finished REAL,
    human_util REAL, human_items INTEGER,
    ai_util REAL, ai_items INTEGER, ai_placements TEXT
);
"""

STABILITY = "stacking_tree"
EVEN_TOL = 1e-9


class GameError(ValueError):
    """``status``: the HTTP status the app answers with."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@functools.lru_cache(maxsize=None)
def default_policy(resolution: int) -> str:
    """The shipped model for its grid, else the best heuristic (``br``), which plays any."""
    from bpp3d.agents.registry import get_policy

    try:
        get_policy(f"pretrained:rs-{resolution}")
        return f"pretrained:rs-{resolution}"
    except ValueError:
        return "br"


@dataclass
class Game:
    id: str
    player: str
    resolution: int
    lookahead: int
    seed: int
    policy: str
    sequence: np.ndarray
    moves: list = field(default_factory=list)
    created: float = 0.0
    finished: float | None = None
    ai: dict | None = None
    env: OnlineBPPEnv = field(init=False, repr=False)
    obs: dict = field(init=False, repr=False)
    done: bool = field(init=False, default=False)

    def __post_init__(self):
        R = self.resolution
        self.env = OnlineBPPEnv(bin_size=(R, R, R), stability=STABILITY,
                                lookahead=self.lookahead)
        self.obs, _ = self.env.reset(options={"sequence": self.sequence})
        self.done = not self.obs["mask"].any()
        for m in list(self.moves):  # replay (a game rebuilt from the store)
            self._step(*m)

    def _step(self, o, x, y) -> None:
        self.obs, _, term, trunc, info = self.env.step((o, x, y))
        if info.get("invalid"):
            raise GameError(409, f"({o}, {x}, {y}) is not a feasible placement")
        self.done = term or trunc

    def move(self, o, x, y) -> None:
        if self.done:
            raise GameError(409, "the game is over")
        for v, name, hi in ((o, "orientation", 2), (x, "x", self.resolution),
                            (y, "y", self.resolution)):
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < hi:
                raise GameError(422, f"{name} must be an integer in [0, {hi}), got {v!r}")
        if not self.obs["mask"][o, x, y]:
            item = [int(v) for v in self.obs["boxes"][0]]
            raise GameError(409, f"item {item} cannot go at ({x}, {y}) with orientation {o}: "
                            "it would collide, leave the bin or be unstable")
        self._step(o, x, y)
        self.moves.append([o, x, y])

    @property
    def bin(self):
        return self.env.state.bin

    def human(self) -> dict:
        return {"utilization": self.bin.utilization, "items": self.bin.n}

    def play_ai(self) -> dict:
        """The AI policy packs the same sequence under the same rule."""
        from bpp3d.evaluate import _policy, run_episode

        R = self.resolution
        env = OnlineBPPEnv(bin_size=(R, R, R), stability=STABILITY, lookahead=self.lookahead)
        search = {"method": "mcts", "simulations": 100} if self.lookahead > 1 else None
        pol = _policy(self.policy, self.seed, STABILITY, search)
        vol = np.prod(self.sequence.astype(np.float64), axis=1)
        r = run_episode(env, pol, self.sequence.copy(), vol, record=True)
        return {"utilization": r.utilization, "items": r.items, "placements": r.placements}

    def state(self) -> dict:
        s = self.env.state
        out = {
            "id": self.id, "player": self.player, "bin": list(self.bin.size),
            "lookahead": self.lookahead, "policy": self.policy, "done": self.done,
            "heightmap": self.bin.heightmap.tolist(),
            "items": [[int(v) for v in it] for it in s.visible() if it.any()],
            "mask": self.obs["mask"].tolist(), "remaining": int(len(s.sequence) - s.index),
            "placements": [_pl(p) for p in self.bin.placements()],
            "utilization": self.bin.utilization, "placed": self.bin.n,
        }
        if self.done and self.ai is not None:
            h = self.human()
            d = h["utilization"] - self.ai["utilization"]
            out["result"] = {"human": h, "ai": self.ai,
                             "winner": "even" if abs(d) <= EVEN_TOL else
                             ("human" if d > 0 else "ai")}
        return out


def _pl(p) -> dict:
    d = p.to_dict()
    d.pop("mass", None)
    return d


class GameStore:
    """Games in SQLite, the ones in play cached in memory. Thread-safe (one lock)."""

    def __init__(self, path: str):
        self.path = path
        self.lock = threading.Lock()
        self.db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.executescript(SCHEMA)
        self.live: dict[str, Game] = {}

    def new(self, player: str, resolution: int = 10, lookahead: int = 1,
            seed: int | None = None, length: int | None = None,
            policy: str | None = None) -> Game:
        from bpp3d.agents.registry import get_policy
        from bpp3d.core import datasets

        player = (player or "").strip()
        if not player or len(player) > 40:
            raise GameError(422, "player must be 1 to 40 characters")
        if resolution not in (10, 20, 50, 100):
            raise GameError(422, f"resolution must be 10, 20, 50 or 100, got {resolution!r}")
        if not 1 <= lookahead <= 10:
            raise GameError(422, f"lookahead must be in 1..10, got {lookahead!r}")
        if length is not None and not 1 <= length <= 500:
            raise GameError(422, f"length must be in 1..500, got {length!r}")
        policy = policy or default_policy(resolution)
        try:
            p = get_policy(policy)
        except ValueError as e:
            raise GameError(422, str(e)) from None
        if hasattr(p, "factor"):  # a model plays its grid or integer multiples of it
            try:
                p.factor((resolution,) * 3)
            except ValueError as e:
                raise GameError(422, str(e)) from None
        seed = int(secrets.randbits(31)) if seed is None else int(seed)
        seq = datasets.generate("rs", 1, resolution, seed).sequences[0]
        if length is not None:
            seq = seq[:length]
        g = Game(secrets.token_hex(8), player, resolution, lookahead, seed, policy,
                 np.asarray(seq, dtype=np.int32), created=time.time())
        with self.lock:
            self.db.execute("INSERT INTO games (id, player, resolution, lookahead, seed, policy,"
                            " sequence, moves, created) VALUES (?, ?, ?, ?, ?, ?, ?, '[]', ?)",
                            (g.id, player, resolution, lookahead, seed, policy,
                             json.dumps(g.sequence.tolist()), g.created))
            self.live[g.id] = g
        if g.done:
            self._finish(g)
        return g

    def get(self, gid: str) -> Game:
        with self.lock:
            if gid in self.live:
                return self.live[gid]
            row = self.db.execute("SELECT id, player, resolution, lookahead, seed, policy, "
                                  "sequence, moves, created, finished, ai_util, ai_items, "
                                  "ai_placements FROM games WHERE id = ?", (gid,)).fetchone()
        if row is None:
            raise GameError(404, f"no game {gid!r}")
        g = Game(row[0], row[1], row[2], row[3], row[4], row[5],
                 np.asarray(json.loads(row[6]), dtype=np.int32), json.loads(row[7]), row[8],
                 row[9])
        if row[9] is not None:
            g.ai = {"utilization": row[10], "items": row[11],
                    "placements": json.loads(row[12] or "[]")}
        with self.lock:
            self.live[gid] = g
        if g.done and g.ai is None:  # the app stopped between the last move and the AI's turn
            self._finish(g)
        return g

    def move(self, gid: str, o, x, y) -> Game:
        g = self.get(gid)
        with self.lock:
            g.move(o, x, y)
            self.db.execute("UPDATE games SET moves = ? WHERE id = ?",
                            (json.dumps(g.moves), gid))
        if g.done:
            self._finish(g)
        return g

    def _finish(self, g: Game) -> None:
        ai = g.play_ai()
        h = g.human()
        with self.lock:
            g.ai, g.finished = ai, time.time()
            self.db.execute("UPDATE games SET finished = ?, human_util = ?, human_items = ?, "
                            "ai_util = ?, ai_items = ?, ai_placements = ? WHERE id = ?",
                            (g.finished, h["utilization"], h["items"], ai["utilization"],
                             ai["items"], json.dumps(ai["placements"]), g.id))

    def record(self, gid: str) -> dict:
        """The stored row of a game (what the stats are made of)."""
        cur = self.db.execute("SELECT id, player, resolution, seed, policy, finished, "
                              "human_util, human_items, ai_util, ai_items FROM games "
                              "WHERE id = ?", (gid,))
        row = cur.fetchone()
        if row is None:
            raise GameError(404, f"no game {gid!r}")
        return dict(zip([c[0] for c in cur.description], row))

    def stats(self) -> dict:
        rows = self.db.execute("SELECT human_util, ai_util FROM games WHERE finished IS NOT "
                               "NULL ORDER BY finished").fetchall()
        h = [r[0] for r in rows]
        a = [r[1] for r in rows]
        d = [x - y for x, y in rows]
        return {"games": len(rows), "human_wins": sum(v > EVEN_TOL for v in d),
                "ai_wins": sum(v < -EVEN_TOL for v in d),
                "evens": sum(abs(v) <= EVEN_TOL for v in d),
                "human_utilization": h, "ai_utilization": a}

    def close(self) -> None:
        self.db.close()
