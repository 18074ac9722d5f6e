"""Durable edge outbox in SQLite (WAL, synchronous=FULL).

Every record is written, with its stream sequence number, before it is sent and deleted
only when the cloud's acknowledgement covers it, so it survives kill -9 and power loss.
Sequence counters live in the same transaction as the record, so a restart never reuses a
number. A size cap with an explicit overflow policy: welfare-critical records (priority 0)
are never dropped; the lowest-priority, oldest records go first; every drop is counted
in ``overflow_log``.
"""

from __future__ import annotations

import functools
import logging
import sqlite3
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from flocktwin.edge.protocol import Ack

log = logging.getLogger(__name__)

SCHEMA = """
CREATE TABLE IF NOT EXISTS records (
    stream TEXT NOT NULL, seq INTEGER NOT NULL, priority INTEGER NOT NULL, kind INTEGER NOT NULL,
    created REAL NOT NULL, size INTEGER NOT NULL, frame BLOB NOT NULL, PRIMARY KEY (stream, seq));
CREATE INDEX IF NOT EXISTS records_prio ON records (priority, created);
CREATE TABLE IF NOT EXISTS sequences (stream TEXT PRIMARY KEY, next_seq INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS overflow_log (
    at REAL NOT NULL, stream TEXT NOT NULL, priority INTEGER NOT NULL, dropped INTEGER NOT NULL);
"""


class OutboxFullError(RuntimeError):
    """Only welfare-critical records remain and the cap is reached; nothing was dropped."""


@dataclass
class PendingRecord:
    stream: str
    seq: int
    priority: int
    kind: int
    created: float
    frame: bytes


def _locked(fn):
    """One connection is shared by the control loop and the network thread: serialise."""

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return fn(self, *args, **kwargs)

    return wrapper


class Outbox:
    """Thread-safe: every method holds the outbox lock."""

    def __init__(self, path: str | Path, cap_bytes: int = 512 * 1024 * 1024) -> None:
        self.bytes_put = 0  # frame bytes committed since this process opened the outbox
        self._lock = threading.RLock()
        self.path = str(path)
        self.cap_bytes = cap_bytes
        self.db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.executescript(SCHEMA)

    @_locked
    def close(self) -> None:
        self.db.close()

    @_locked
    def put(self, stream: str, priority: int, kind: int, created: float, build: Callable[[int], bytes]) -> int:
        """Assign the next seq of ``stream``, build the frame with it and store both in one
        transaction. Returns the seq."""
        if not 0 <= priority <= 9:
            raise ValueError(f"priority must be 0..9, got {priority}")
        cur = self.db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        try:
            row = cur.execute("SELECT next_seq FROM sequences WHERE stream=?", (stream,)).fetchone()
            seq = 0 if row is None else int(row[0])
            frame = build(seq)
            self._make_room(cur, len(frame), priority, created)
            cur.execute(
                "INSERT INTO records VALUES (?,?,?,?,?,?,?)", (stream, seq, priority, kind, created, len(frame), frame)
            )
            cur.execute(
                "INSERT INTO sequences VALUES (?,?) ON CONFLICT(stream) DO UPDATE SET next_seq=excluded.next_seq",
                (stream, seq + 1),
            )
            cur.execute("COMMIT")
        except BaseException:
            cur.execute("ROLLBACK")
            raise
        self.bytes_put += len(frame)
        return seq

    def _make_room(self, cur: sqlite3.Cursor, need: int, priority: int, now: float) -> None:
        used = int(cur.execute("SELECT COALESCE(SUM(size),0) FROM records").fetchone()[0])
        while used + need > self.cap_bytes:
            victim = cur.execute(
                "SELECT stream, seq, priority, size FROM records WHERE priority>0 AND priority>=? "
                "ORDER BY priority DESC, created ASC LIMIT 1",
                (min(priority, 9) if priority > 0 else 1,),
            ).fetchone()
            if victim is None:
                raise OutboxFullError(
                    f"outbox full ({used} bytes) with only records of priority "
                    f"<= {priority} left; a welfare record is never dropped"
                )
            cur.execute("DELETE FROM records WHERE stream=? AND seq=?", (victim[0], victim[1]))
            cur.execute("INSERT INTO overflow_log VALUES (?,?,?,1)", (now, victim[0], victim[2]))
            log.warning("outbox over its cap: dropped %s#%d (priority %d)", victim[0], victim[1], victim[2])
            used -= int(victim[3])

    @_locked
    def pending(self, limit: int = 1000, max_priority: int = 9) -> list[PendingRecord]:
        rows = self.db.execute(
            "SELECT stream, seq, priority, kind, created, frame FROM records WHERE priority<=? "
            "ORDER BY priority ASC, created ASC, seq ASC LIMIT ?",
            (max_priority, limit),
        ).fetchall()
        return [PendingRecord(*r) for r in rows]

    def iter_pending(self) -> Iterator[PendingRecord]:
        yield from self.pending(limit=1 << 30)

    @_locked
    def on_ack(self, ack: Ack) -> int:
        """Delete what the ack covers (watermark and selective acks). Returns the count."""
        cur = self.db.cursor()
        cur.execute("BEGIN IMMEDIATE")
        n = 0
        for stream, wm in ack.watermarks.items():
            n += cur.execute("DELETE FROM records WHERE stream=? AND seq<=?", (stream, wm)).rowcount
        for stream, seqs in ack.sack.items():
            for s in seqs:
                n += cur.execute("DELETE FROM records WHERE stream=? AND seq=?", (stream, s)).rowcount
        cur.execute("COMMIT")
        return n

    @_locked
    def count(self) -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM records").fetchone()[0])

    @_locked
    def size_bytes(self) -> int:
        return int(self.db.execute("SELECT COALESCE(SUM(size),0) FROM records").fetchone()[0])

    @_locked
    def dropped(self) -> dict[int, int]:
        """Records dropped by the overflow policy, by priority."""
        rows = self.db.execute("SELECT priority, SUM(dropped) FROM overflow_log GROUP BY priority").fetchall()
        return {int(p): int(n) for p, n in rows}

    @_locked
    def next_seq(self, stream: str) -> int:
        row = self.db.execute("SELECT next_seq FROM sequences WHERE stream=?", (stream,)).fetchone()
        return 0 if row is None else int(row[0])
