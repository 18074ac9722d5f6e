"""Cloud record store: SQLite by default, PostgreSQL when given ``postgresql://…``.

Writes are idempotent: (farm, stream, seq) is the primary key and inserts use
``ON CONFLICT DO NOTHING``, so replays and duplicates change nothing. The schema is
created idempotently. Per-stream watermarks (all seqs up to it are stored) are kept in
the same transaction as the record, so acknowledgements survive a cloud restart.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flocktwin.edge.protocol import KIND_OF, Ack, Envelope

_DDL = [
    """CREATE TABLE IF NOT EXISTS {p}records (
        farm TEXT NOT NULL, stream TEXT NOT NULL, seq BIGINT NOT NULL, kind INTEGER NOT NULL,
        t DOUBLE PRECISION NOT NULL, body TEXT NOT NULL, PRIMARY KEY (farm, stream, seq))""",
    """CREATE TABLE IF NOT EXISTS {p}watermarks (
        farm TEXT NOT NULL, stream TEXT NOT NULL, wm BIGINT NOT NULL, PRIMARY KEY (farm, stream))""",
]


class StoreError(RuntimeError):
    """The record store cannot be opened; the message is one line saying why."""


def check_store(url: str) -> None:
    """Open the store once, create its tables and close it: a missing SQLite folder, a
    missing PostgreSQL database or refused credentials become one ``StoreError`` at
    start-up instead of a failure on every record."""
    if not url.startswith(("postgresql://", "postgres://")):
        path = Path(url.removeprefix("sqlite:///"))
        if not path.parent.is_dir():
            raise StoreError(f"no folder {str(path.parent)!r} for the SQLite store {str(path)!r}; create it first")
    try:
        CloudStore(url).close()
    except Exception as exc:  # sqlite3 and psycopg errors alike: report the cause, not a traceback
        first = " ".join(str(exc).split())  # psycopg's messages span lines
        raise StoreError(f"cannot open the store {_redact(url)!r}: {type(exc).__name__}: {first}") from exc


def _redact(url: str) -> str:
    """The URL without a password (``postgresql://user:secret@host`` -> ``user:***@host``)."""
    head, sep, tail = url.partition("@")
    if not sep or "://" not in head:
        return url
    scheme, _, cred = head.partition("://")
    user, colon, _ = cred.partition(":")
    return f"{scheme}://{user}{':***' if colon else ''}@{tail}"


@dataclass
class CloudStore:
    """A connection to the record store. ``prefix`` namespaces the tables (tests)."""

    url: str = "flocktwin-cloud.db"
    prefix: str = ""

    def __post_init__(self) -> None:
        self.pg = self.url.startswith(("postgresql://", "postgres://"))
        if self.pg:
            import psycopg

            self.conn: Any = psycopg.connect(self.url, autocommit=False)
            self.ph = "%s"
        else:
            path = self.url.removeprefix("sqlite:///")
            self.conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.ph = "?"
        self._exec_ddl()

    def _exec_ddl(self) -> None:
        cur = self.conn.cursor()
        for ddl in _DDL:
            cur.execute(ddl.format(p=self.prefix))
        if self.pg:
            self.conn.commit()

    def _q(self, sql: str) -> str:
        return sql.format(p=self.prefix).replace("?", self.ph)

    def close(self) -> None:
        self.conn.close()

    def ingest(self, msg: Envelope) -> bool:
        """Store a record; True if it was new, False for a duplicate (nothing changed)."""
        return self.ingest_many([msg])[0]

    def ingest_many(self, msgs: list[Envelope]) -> list[bool]:
        """Store records in one transaction (all or none); per record, True if it was new.
        The watermarks of the streams touched move in the same transaction."""
        cur = self.conn.cursor()
        if not self.pg:
            cur.execute("BEGIN IMMEDIATE")
        try:
            out = []
            touched: set[tuple[str, str]] = set()
            for msg in msgs:
                kind = int(KIND_OF[type(msg)])
                body = json.dumps(msg.model_dump(mode="json"), separators=(",", ":"))
                cur.execute(
                    self._q("INSERT INTO {p}records VALUES (?,?,?,?,?,?) ON CONFLICT DO NOTHING"),
                    (msg.farm, msg.stream, msg.seq, kind, msg.t, body),
                )
                new = cur.rowcount == 1
                out.append(new)
                if new:
                    touched.add((msg.farm, msg.stream))
            for farm, stream in sorted(touched):
                self._advance(cur, farm, stream)
            if self.pg:
                self.conn.commit()
            else:
                cur.execute("COMMIT")
        except BaseException:
            self.conn.rollback() if self.pg else cur.execute("ROLLBACK")
            raise
        return out

    def _advance(self, cur: Any, farm: str, stream: str) -> None:
        row = cur.execute(self._q("SELECT wm FROM {p}watermarks WHERE farm=? AND stream=?"), (farm, stream)).fetchone()
        wm = -1 if row is None else int(row[0])
        while (
            cur.execute(
                self._q("SELECT 1 FROM {p}records WHERE farm=? AND stream=? AND seq=?"), (farm, stream, wm + 1)
            ).fetchone()
            is not None
        ):
            wm += 1
        cur.execute(
            self._q("INSERT INTO {p}watermarks VALUES (?,?,?) ON CONFLICT (farm, stream) DO UPDATE SET wm=excluded.wm"),
            (farm, stream, wm),
        )

    def ack_for(self, farm: str, max_sack: int = 256) -> Ack:
        """The acknowledgement for a farm: watermarks and stored seqs above them."""
        cur = self.conn.cursor()
        wms = {
            s: int(w)
            for s, w in cur.execute(self._q("SELECT stream, wm FROM {p}watermarks WHERE farm=?"), (farm,)).fetchall()
        }
        sack: dict[str, list[int]] = {}
        rows = cur.execute(
            self._q(
                "SELECT r.stream, r.seq FROM {p}records r LEFT JOIN {p}watermarks w "
                "ON r.farm=w.farm AND r.stream=w.stream WHERE r.farm=? AND r.seq > "
                "COALESCE(w.wm, -1) ORDER BY r.stream, r.seq"
            ),
            (farm,),
        ).fetchall()
        for s, q in rows:
            lst = sack.setdefault(s, [])
            if len(lst) < max_sack:
                lst.append(int(q))
        if self.pg:
            self.conn.commit()
        return Ack(farm=farm, watermarks=wms, sack=sack)

    def count(self, farm: str | None = None) -> int:
        cur = self.conn.cursor()
        if farm is None:
            n = cur.execute(self._q("SELECT COUNT(*) FROM {p}records")).fetchone()[0]
        else:
            n = cur.execute(self._q("SELECT COUNT(*) FROM {p}records WHERE farm=?"), (farm,)).fetchone()[0]
        if self.pg:
            self.conn.commit()
        return int(n)

    def drop_tables(self) -> None:
        """Remove this store's tables (tests)."""
        cur = self.conn.cursor()
        for t in ("records", "watermarks"):
            cur.execute(f"DROP TABLE IF EXISTS {self.prefix}{t}")
        if self.pg:
            self.conn.commit()
