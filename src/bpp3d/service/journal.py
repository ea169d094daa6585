"""The planning service's journal: every open pallet and every reported placement, in SQLite
(standard library), committed before the reply goes out. A server killed at any point and
restarted rebuilds each open pallet from it exactly (:meth:`Journal.open_pallets`).

WAL mode with ``synchronous=NORMAL``: a commit is in the operating system's hands when
``commit`` returns, so a killed process loses nothing (a power cut may lose the last
commits, never corrupt the file).
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from bpp3d.service.pallet import Box, PalletSpec

SCHEMA = """
CREATE TABLE IF NOT EXISTS pallets (
    pallet TEXT PRIMARY KEY,
    spec TEXT NOT NULL,
    opened REAL NOT NULL,
    closed REAL
);
CREATE TABLE IF NOT EXISTS placements (
    pallet TEXT NOT NULL REFERENCES pallets(pallet),
    seq INTEGER NOT NULL,
    box TEXT NOT NULL,
    at REAL NOT NULL,
    PRIMARY KEY (pallet, seq)
);
"""


class JournalError(OSError):
    pass


class Journal:
    def __init__(self, path: str | Path):
        self.path = str(path)
        try:
            self.db = sqlite3.connect(self.path, isolation_level=None)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            self.db.executescript(SCHEMA)
        except sqlite3.DatabaseError as e:
            raise JournalError(f"journal {self.path}: {e}") from None

    def _tx(self, sql: str, args: tuple) -> None:
        try:
            with self.db:
                self.db.execute("BEGIN IMMEDIATE")
                self.db.execute(sql, args)
        except sqlite3.Error as e:
            raise JournalError(f"journal write failed: {e}") from None

    def open(self, spec: PalletSpec) -> None:
        # a pallet id closed earlier may be opened again: its old rows go first
        try:
            with self.db:
                self.db.execute("BEGIN IMMEDIATE")
                self.db.execute("DELETE FROM placements WHERE pallet = ?", (spec.pallet,))
                self.db.execute("DELETE FROM pallets WHERE pallet = ?", (spec.pallet,))
                self.db.execute("INSERT INTO pallets VALUES (?, ?, ?, NULL)",
                                (spec.pallet, json.dumps(spec.to_dict()), time.time()))
        except sqlite3.Error as e:
            raise JournalError(f"journal write failed: {e}") from None

    def place(self, pallet: str, seq: int, box: Box) -> None:
        self._tx("INSERT INTO placements VALUES (?, ?, ?, ?)",
                 (pallet, int(seq), json.dumps(box.to_dict()), time.time()))

    def close(self, pallet: str) -> None:
        self._tx("UPDATE pallets SET closed = ? WHERE pallet = ?", (time.time(), pallet))

    def open_pallets(self) -> list[tuple[PalletSpec, list[Box]]]:
        """Every pallet not closed, with its placements in order."""
        out = []
        rows = self.db.execute("SELECT pallet, spec FROM pallets WHERE closed IS NULL "
                               "ORDER BY opened").fetchall()
        for pid, spec in rows:
            boxes = []
            for (b,) in self.db.execute("SELECT box FROM placements WHERE pallet = ? "
                                        "ORDER BY seq", (pid,)):
                d = json.loads(b)
                boxes.append(Box(tuple(d["item_cm"]), int(d["orientation"]),
                                 tuple(d["size_cm"]), tuple(d["pos_cm"])))
            out.append((PalletSpec.from_dict(json.loads(spec)), boxes))
        return out

    def close_db(self) -> None:
        self.db.close()
