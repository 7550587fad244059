"""The mission journal: SQLite in WAL mode with full synchronisation, under the state directory.

Each mission is a row of ``missions`` and a sequence of ``events``: the facts its state is
folded from, each written with the notices it led to in one transaction, before anything is
done about it. A daemon killed at any moment (or a power cut: every commit is synced) resumes
from exactly what was written.

The journal is the mission's only truth, so it checks itself on open and refuses to be used
when it is damaged, rather than forget or repeat what it recorded. Beside the database, a
*commit marker* (``journal.sqlite3.commit``) holds the last mission and event ids committed;
it is rewritten in place after every commit. SQLite cannot tell a write-ahead log that was
deleted, truncated or overwritten from one that was never written (it quietly reads the
database as of an older commit), nor a database truncated to nothing from a new one; the
marker can. Opening checks, on a read-only connection that changes nothing on disk:

- the marker says something was committed but the database is missing or empty;
- ``PRAGMA quick_check`` finds damage, or SQLite cannot read the file at all;
- the database ends before the last commit the marker names (a lost or damaged WAL).

The marker is written after its commit is synced and is not synced itself: after a power
cut it may lag the database (which opening accepts and brings up to date), never lead it.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

log = structlog.get_logger("choral.journal")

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


class JournalDamaged(JournalError):
    """The journal failed its checks on open: the daemon must not start on it."""


#: The commit marker's layout: one line, padded to a fixed size so that it is rewritten in place.
MARKER_SIZE = 64
_MARKER_PREFIX = "choral-journal-commit/1"


def marker_path(path: Path) -> Path:
    return path.with_name(path.name + ".commit")


def _marker_text(missions: int, events: int) -> bytes:
    line = f"{_MARKER_PREFIX} missions={missions} events={events}"
    return line.ljust(MARKER_SIZE - 1).encode("ascii") + b"\n"


def read_marker(path: Path) -> tuple[int, int] | None:
    """``(last mission id, last event id)`` from the commit marker of the journal ``path``;
    None when there is no marker; :class:`JournalDamaged` when it is not one."""
    marker = marker_path(path)
    try:
        raw = marker.read_bytes()[: MARKER_SIZE * 2]
    except FileNotFoundError:
        return None
    except OSError as e:
        raise JournalDamaged(
            _damaged(path, f"its commit marker {marker} cannot be read: {e.strerror}")
        ) from e
    words = raw.decode("ascii", errors="replace").split()
    try:
        if words[0] != _MARKER_PREFIX:
            raise ValueError(words[0])
        fields = dict(w.split("=", 1) for w in words[1:])
        return int(fields["missions"]), int(fields["events"])
    except (IndexError, KeyError, ValueError):
        raise JournalDamaged(_damaged(path, f"its commit marker {marker} is not one: {raw[:80]!r}")) from None


def _damaged(path: Path, what: str) -> str:
    aside = path.parent / "damaged"
    return (
        f"{path}: the journal is damaged: {what}. The daemon will not start on it: it would forget "
        "or repeat what the journal recorded. Keep it for inspection and start afresh with "
        f"`mkdir -p {aside} && mv {path}* {aside}/`, or restore the journal and its -wal file "
        "from a backup."
    )


def check_journal(path: Path) -> tuple[int, int] | None:
    """Check the journal at ``path`` without changing it; the last (mission, event) ids it holds,
    None when there is no journal yet. :class:`JournalDamaged` says what is wrong."""
    marker = read_marker(path)
    wal = path.with_name(path.name + "-wal")
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        size = None
    if size is None or size == 0:
        if marker is not None and marker != (0, 0):
            state = "missing" if size is None else "empty (0 bytes)"
            raise JournalDamaged(
                _damaged(
                    path,
                    f"the database is {state}, but its commit marker says mission {marker[0]} and event "
                    f"{marker[1]} were committed",
                )
            )
        if size == 0 and wal.exists() and wal.stat().st_size > 0:
            raise JournalDamaged(_damaged(path, f"the database is empty but {wal} is not"))
        return None
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None)
    except sqlite3.Error as e:
        raise JournalDamaged(_damaged(path, f"SQLite cannot open it: {e}")) from e
    try:
        problems = [str(r[0]) for r in db.execute("PRAGMA quick_check(20)").fetchall()]
        if problems != ["ok"]:
            raise JournalDamaged(_damaged(path, "PRAGMA quick_check reports " + "; ".join(problems)))
        tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        missions = events = 0
        if "missions" in tables:
            missions = db.execute("SELECT COALESCE(MAX(id), 0) FROM missions").fetchone()[0]
        if "events" in tables:
            events = db.execute("SELECT COALESCE(MAX(id), 0) FROM events").fetchone()[0]
    except sqlite3.Error as e:
        raise JournalDamaged(_damaged(path, f"SQLite cannot read it: {e}")) from e
    finally:
        db.close()
    if marker is not None and (missions < marker[0] or events < marker[1]):
        raise JournalDamaged(
            _damaged(
                path,
                f"it ends at mission {missions} and event {events}, but mission {marker[0]} and event "
                f"{marker[1]} were committed: its write-ahead log {wal} is missing, truncated or "
                "overwritten, and opening it would resume from an older state",
            )
        )
    return missions, events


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
        self._marker: int | None = None  # the commit marker's descriptor
        self.recovered_marker = False  # opened without a marker (a journal from before markers)

    def open(self) -> None:
        """Check the journal (:class:`JournalDamaged` when it is damaged), then open it."""
        found = check_journal(self.path)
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
        self.recovered_marker = found is not None and found != (0, 0) and read_marker(self.path) is None
        if self.recovered_marker:
            log.warning("journal_marker_missing", journal=str(self.path), last_ids=found)
        try:
            self._open_marker()
        except OSError as e:
            self.close()
            raise JournalError(f"{marker_path(self.path)}: cannot write the commit marker: {e}") from e

    def _open_marker(self) -> None:
        marker = marker_path(self.path)
        if not marker.exists():  # a new journal (or one from before markers): write it whole, synced
            tmp = marker.with_name(marker.name + ".tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o640)
            try:
                os.write(fd, _marker_text(*self.last_ids()))
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, marker)
            dir_fd = os.open(marker.parent, os.O_RDONLY | os.O_CLOEXEC)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        self._marker = os.open(marker, os.O_WRONLY | os.O_CLOEXEC)
        self._mark()

    def last_ids(self) -> tuple[int, int]:
        """The last mission id and the last event id written."""
        db = self.db
        missions = db.execute("SELECT COALESCE(MAX(id), 0) FROM missions").fetchone()[0]
        events = db.execute("SELECT COALESCE(MAX(id), 0) FROM events").fetchone()[0]
        return int(missions), int(events)

    def _mark(self) -> None:
        """Record the last commit in the marker (after the commit is synced; see the module)."""
        if self._marker is not None:
            os.pwrite(self._marker, _marker_text(*self.last_ids()), 0)

    def close(self) -> None:
        if self._marker is not None:
            with contextlib.suppress(OSError):
                os.close(self._marker)
            self._marker = None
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
        try:
            cur = self.db.execute(
                "INSERT INTO missions (name, spec, phase) VALUES (?, ?, ?)", (name, json.dumps(spec), phase)
            )
            self._mark()
        except (sqlite3.Error, OSError) as e:
            raise JournalError(f"{self.path}: cannot write the journal: {e}") from e
        assert cur.lastrowid is not None
        return cur.lastrowid

    def _mission(self, row: tuple[Any, ...]) -> MissionRecord:
        return MissionRecord(row[0], row[1], json.loads(row[2]), row[3], row[4], row[5])

    def _read(self, query: str, args: tuple[Any, ...] = ()) -> list[Any]:
        try:
            return self.db.execute(query, args).fetchall()
        except sqlite3.Error as e:
            raise JournalError(f"{self.path}: cannot read the journal: {e}") from e

    def mission(self, mission_id: int) -> MissionRecord:
        rows = self._read(
            "SELECT id, name, spec, phase, outcome, at_s FROM missions WHERE id = ?", (mission_id,)
        )
        row = rows[0] if rows else None
        if row is None:
            raise JournalError(f"{self.path}: no mission {mission_id}")
        return self._mission(row)

    def latest_mission(self) -> MissionRecord | None:
        rows = self._read(
            "SELECT id, name, spec, phase, outcome, at_s FROM missions ORDER BY id DESC LIMIT 1"
        )
        return self._mission(rows[0]) if rows else None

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
            self._mark()
        except (sqlite3.Error, OSError) as e:
            raise JournalError(f"{self.path}: cannot write the journal: {e}") from e
        return out

    def events(self, mission_id: int, after: int = 0, *, facts_only: bool = False) -> list[EventRecord]:
        query = "SELECT id, at_s, type, data, fact FROM events WHERE mission_id = ? AND id > ?"
        if facts_only:
            query += " AND fact = 1"
        rows = self._read(query + " ORDER BY id", (mission_id, after))
        return [EventRecord(r[0], r[1], r[2], json.loads(r[3]), bool(r[4])) for r in rows]
