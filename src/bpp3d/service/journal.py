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
CREATE TABLE IF NOT EXISTS corrections (
    pallet TEXT NOT NULL REFERENCES pallets(pallet),
    seq INTEGER NOT NULL,
    try INTEGER NOT NULL,
    correction TEXT NOT NULL,
    at REAL NOT NULL,
    PRIMARY KEY (pallet, seq, try)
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
                self.db.execute("DELETE FROM corrections WHERE pallet = ?", (spec.pallet,))
                self.db.execute("DELETE FROM pallets WHERE pallet = ?", (spec.pallet,))
                self.db.execute("INSERT INTO pallets VALUES (?, ?, ?, NULL)",
                                (spec.pallet, json.dumps(spec.to_dict()), time.time()))
        except sqlite3.Error as e:
            raise JournalError(f"journal write failed: {e}") from None

    def place(self, pallet: str, seq: int, box: Box, tries: int = 0,
              pending: dict | None = None, replace: bool = False) -> None:
        """Box ``seq`` as reported (``replace``: re-placed after a correction, in place of the
        pose it had), with the corrections issued for it so far and the one ``pending``."""
        row = {**box.to_dict(), "tries": int(tries), "pending": pending}
        try:
            with self.db:
                self.db.execute("BEGIN IMMEDIATE")
                self.db.execute(f"INSERT {'OR REPLACE ' if replace else ''}INTO placements "
                                "VALUES (?, ?, ?, ?)",
                                (pallet, int(seq), json.dumps(row), time.time()))
                if pending is not None:
                    self.db.execute("INSERT INTO corrections VALUES (?, ?, ?, ?, ?)",
                                    (pallet, int(seq), int(pending["try"]),
                                     json.dumps(pending), time.time()))
        except sqlite3.Error as e:
            raise JournalError(f"journal write failed: {e}") from None

    def corrections(self, pallet: str) -> list[dict]:
        """Every correction issued on ``pallet``, in order."""
        return [json.loads(c) for (c,) in self.db.execute(
            "SELECT correction FROM corrections WHERE pallet = ? ORDER BY seq, try", (pallet,))]

    def close(self, pallet: str) -> None:
        self._tx("UPDATE pallets SET closed = ? WHERE pallet = ?", (time.time(), pallet))

    def open_pallets(self) -> list[tuple[PalletSpec, list[Box], int, dict | None]]:
        """Every pallet not closed: its placements in order, the corrections issued for the
        last box and the one pending (None if none)."""
        out = []
        rows = self.db.execute("SELECT pallet, spec FROM pallets WHERE closed IS NULL "
                               "ORDER BY opened").fetchall()
        for pid, spec in rows:
            boxes, tries, pending = [], 0, None
            for (b,) in self.db.execute("SELECT box FROM placements WHERE pallet = ? "
                                        "ORDER BY seq", (pid,)):
                d = json.loads(b)
                boxes.append(Box.from_dict(d))
                tries, pending = int(d.get("tries", 0)), d.get("pending")
            out.append((PalletSpec.from_dict(json.loads(spec)), boxes, tries, pending))
        return out

    def close_db(self) -> None:
        self.db.close()
