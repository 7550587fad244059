"""The mission journal: SQLite in WAL mode with full synchronisation, under the state directory.

Each mission is a row of ``missions`` and a sequence of ``events``: the facts its state is
folded from, each written with the notices it led to in one transaction, before anything is
done about it. A daemon killed at any moment (or a power cut: every commit is synced) resumes
from exactly what was written.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The layout this code reads and writes (``PRAGMA user_version``).
SCHEMA_VERSION = 2

SCHEMA = """
CREATE TABLE IF NOT EXISTS missions (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    phase TEXT NOT NULL,
    outcome TEXT,
    at_s REAL NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY,
    mission_id INTEGER NOT NULL REFERENCES missions(id),
    at_s REAL NOT NULL,
    type TEXT NOT NULL,
    fact INTEGER NOT NULL,
    data TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_by_mission ON events (mission_id, id);
"""


class JournalError(Exception):
    """The journal cannot be opened, read or written."""


@dataclass(frozen=True, slots=True)
class MissionRecord:
    id: int
    name: str
    spec: dict[str, Any]
    phase: str
    outcome: str | None
    at_s: float


@dataclass(frozen=True, slots=True)
class EventRecord:
    """One journal row: a fact (``fact`` True) or a notice."""

    id: int
    at_s: float
    type: str
    data: dict[str, Any]
    fact: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {"type": self.type, "at_s": round(self.at_s, 3), **self.data}


class Journal:
    """One SQLite file; construct, then ``open()``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._db: sqlite3.Connection | None = None

    def open(self) -> None:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            db.execute("PRAGMA foreign_keys=ON")
            version = db.execute("PRAGMA user_version").fetchone()[0]
            has_tables = db.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'").fetchone()[0]
            if has_tables and version != SCHEMA_VERSION:
                db.close()
                raise JournalError(
                    f"{self.path}: journal layout {version}, this daemon reads layout {SCHEMA_VERSION}; "
                    "move the old journal aside to start afresh"
                )
            db.executescript(SCHEMA)
            db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except (OSError, sqlite3.Error) as e:
            raise JournalError(f"{self.path}: cannot open the journal: {e}") from e
        self._db = db

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise JournalError(f"{self.path}: the journal is not open (call open() first)")
        return self._db

    # -- missions ------------------------------------------------------------------------

    def create_mission(self, name: str, spec: dict[str, Any], phase: str) -> int:
        cur = self.db.execute(
            "INSERT INTO missions (name, spec, phase) VALUES (?, ?, ?)", (name, json.dumps(spec), phase)
        )
        assert cur.lastrowid is not None
        return cur.lastrowid

    def _mission(self, row: tuple[Any, ...]) -> MissionRecord:
        return MissionRecord(row[0], row[1], json.loads(row[2]), row[3], row[4], row[5])

    def mission(self, mission_id: int) -> MissionRecord:
        row = self.db.execute(
            "SELECT id, name, spec, phase, outcome, at_s FROM missions WHERE id = ?", (mission_id,)
        ).fetchone()
        if row is None:
            raise JournalError(f"{self.path}: no mission {mission_id}")
        return self._mission(row)

    def latest_mission(self) -> MissionRecord | None:
        row = self.db.execute(
            "SELECT id, name, spec, phase, outcome, at_s FROM missions ORDER BY id DESC LIMIT 1"
        ).fetchone()
        return None if row is None else self._mission(row)

    # -- events --------------------------------------------------------------------------

    def append(
        self,
        mission_id: int,
        at_s: float,
        fact: tuple[str, Mapping[str, Any]] | None,
        notices: Iterable[tuple[str, Mapping[str, Any]]] = (),
        *,
        phase: str | None = None,
        outcome: str | None = None,
    ) -> list[EventRecord]:
        """Write a fact and its notices, and the mission's new phase, in one synced transaction."""
        rows = ([(fact[0], fact[1], True)] if fact is not None else []) + [(k, d, False) for k, d in notices]
        db = self.db
        out: list[EventRecord] = []
        try:
            db.execute("BEGIN IMMEDIATE")
            try:
                for kind, data, is_fact in rows:
                    cur = db.execute(
                        "INSERT INTO events (mission_id, at_s, type, fact, data) VALUES (?, ?, ?, ?, ?)",
                        (mission_id, at_s, kind, int(is_fact), json.dumps(data)),
                    )
                    assert cur.lastrowid is not None
                    out.append(EventRecord(cur.lastrowid, at_s, kind, dict(data), is_fact))
                db.execute(
                    "UPDATE missions SET at_s = MAX(at_s, ?), phase = COALESCE(?, phase), "
                    "outcome = COALESCE(?, outcome) WHERE id = ?",
                    (at_s, phase, outcome, mission_id),
                )
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")
        except sqlite3.Error as e:
            raise JournalError(f"{self.path}: cannot write the journal: {e}") from e
        return out

    def events(self, mission_id: int, after: int = 0, *, facts_only: bool = False) -> list[EventRecord]:
        query = "SELECT id, at_s, type, data, fact FROM events WHERE mission_id = ? AND id > ?"
        if facts_only:
            query += " AND fact = 1"
        rows = self.db.execute(query + " ORDER BY id", (mission_id, after)).fetchall()
        return [EventRecord(r[0], r[1], r[2], json.loads(r[3]), bool(r[4])) for r in rows]
