"""Estimation runs in SQLite (WAL): they survive a restart; a run cut short is marked so.

The unloaded reference of tared forces lives in the same file (one row: its run, joints,
the setup it was taken with, and its frames): a restarted server takes it up again.

Each row holds one :class:`app.contracts.runs.Run` as its JSON (the contract the API
sends), beside the columns queries need. The store knows nothing of HTTP or threads beyond
its own lock: every method is one short transaction on one connection.
"""

from __future__ import annotations

import io
import json
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from pydantic import ValidationError

from app.contracts.runs import FINAL_STATUSES, Run
from model.errors import TriRodError

INTERRUPTED_MESSAGE = "interrupted: the server stopped before the run finished"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS estimation_runs (
    id          TEXT PRIMARY KEY,
    status      TEXT NOT NULL,
    created_at  REAL NOT NULL,
    record      TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS estimation_runs_created ON estimation_runs (created_at);
CREATE TABLE IF NOT EXISTS unloaded_reference (
    slot        INTEGER PRIMARY KEY CHECK (slot = 1),
    record      TEXT NOT NULL,
    frames      BLOB NOT NULL
);
"""


class StoreError(TriRodError):
    """The run store file cannot be used (not a database, locked, unwritable)."""


class RunStore:
    """Runs of one SQLite file. Thread-safe (one connection behind a lock)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute("PRAGMA busy_timeout=5000")
            self._db.executescript(_SCHEMA)
        except (sqlite3.DatabaseError, OSError) as exc:
            raise StoreError(f"{self.path}: cannot be used as the run store ({exc}); move it away or choose "
                             "another --data-dir") from None
        self._lock = threading.Lock()
        self.interrupted_at_open = self.mark_interrupted()

    @property
    def journal_mode(self) -> str:
        with self._lock:
            return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # --- writes ----------------------------------------------------------------------
    @staticmethod
    def new_id() -> str:
        return uuid.uuid4().hex[:12]

    def put(self, run: Run) -> None:
        """Insert or replace a run (its JSON is the record)."""
        with self._lock:
            self._db.execute(
                "INSERT INTO estimation_runs (id, status, created_at, record) VALUES (?,?,?,?) "
                "ON CONFLICT(id) DO UPDATE SET status=excluded.status, record=excluded.record",
                (run.id, run.status, run.created_at, run.model_dump_json()),
            )

    def mark_interrupted(self) -> int:
        """Runs still queued or running become failed (interrupted), their partial results kept:
        at open, those a previous process left behind; at shutdown, those it could not finish."""
        now = time.time()
        with self._lock:
            rows = self._db.execute(
                "SELECT record FROM estimation_runs WHERE status IN ('queued','running')").fetchall()
        n = 0
        for (record,) in rows:
            run = _parse(record)
            if run is None:
                continue
            self.put(run.model_copy(update={"status": "failed", "phase": "finished", "message": INTERRUPTED_MESSAGE,
                                            "finished_at": now}))
            n += 1
        return n

    def put_reference(self, record: dict[str, Any], frames: list[np.ndarray] | tuple[np.ndarray, ...]) -> None:
        """Keep the unloaded reference: ``record`` (JSON-ready) and its frames (8-bit images)."""
        buf = io.BytesIO()
        np.savez_compressed(buf, *[np.asarray(f, dtype=np.uint8) for f in frames])
        with self._lock:
            self._db.execute("INSERT INTO unloaded_reference (slot, record, frames) VALUES (1,?,?) "
                             "ON CONFLICT(slot) DO UPDATE SET record=excluded.record, frames=excluded.frames",
                             (json.dumps(record), buf.getvalue()))

    def clear_reference(self) -> None:
        with self._lock:
            self._db.execute("DELETE FROM unloaded_reference")

    def reference(self) -> tuple[dict[str, Any], list[np.ndarray]] | None:
        """The kept unloaded reference (record, frames), or None (none kept, or unreadable)."""
        with self._lock:
            row = self._db.execute("SELECT record, frames FROM unloaded_reference WHERE slot=1").fetchone()
        if row is None:
            return None
        try:
            with np.load(io.BytesIO(row[1])) as z:
                frames = [z[f"arr_{i}"] for i in range(len(z.files))]
            return json.loads(row[0]), frames
        except (ValueError, OSError, KeyError):  # a row another version wrote: no reference
            return None

    # --- reads -----------------------------------------------------------------------
    def get(self, run_id: str) -> Run | None:
        with self._lock:
            row = self._db.execute("SELECT record FROM estimation_runs WHERE id=?", (run_id,)).fetchone()
        return None if row is None else _parse(row[0])

    def list(self, *, limit: int = 50, status: str | None = None) -> tuple[list[Run], int]:
        """Newest first, at most ``limit``; and the total count (with the status filter)."""
        where, args = ("WHERE status=?", (status,)) if status else ("", ())
        with self._lock:
            rows = self._db.execute(
                f"SELECT record FROM estimation_runs {where} ORDER BY created_at DESC LIMIT ?", (*args, int(limit))
            ).fetchall()
            total = self._db.execute(f"SELECT COUNT(*) FROM estimation_runs {where}", args).fetchone()[0]
        runs = [r for r in (_parse(row[0]) for row in rows) if r is not None]
        return runs, int(total)

    def latest_results(self, limit: int = 20) -> list[Run]:
        """The newest finished runs with a result (the page's history after a reload)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT record FROM estimation_runs WHERE status IN ('done','failed','cancelled') "
                "ORDER BY created_at DESC LIMIT ?", (int(limit) * 3,)).fetchall()
        runs = [r for r in (_parse(row[0]) for row in rows) if r is not None and r.result is not None]
        return runs[:limit]


def _parse(record: str) -> Run | None:
    try:
        return Run.model_validate_json(record)
    except ValidationError:  # a row of another version: skipped, not fatal
        return None


__all__ = ["FINAL_STATUSES", "INTERRUPTED_MESSAGE", "RunStore", "StoreError"]
