"""The cloud store's schema comes from its Alembic migrations, from the first table on:
on SQLite and, under CI, the real PostgreSQL (must not skip there), an empty database is
brought to head and then matches ``cloud/db.py`` exactly (autogenerate finds nothing to
do); a store made by the ingester before the migrations keeps its records; downgrade to
base removes every table."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from flocktwin.cloud import db
from flocktwin.cloud.store import CloudStore
from test_cloud_support import backends, day_records, store_url

pytestmark = pytest.mark.services


def _diff(engine: sa.Engine) -> list:
    with engine.connect() as conn:
        mc = MigrationContext.configure(conn, opts={"compare_type": True})
        return compare_metadata(mc, db.metadata)


@pytest.mark.parametrize("kind", backends())
def test_migrations_match_the_schema(kind, tmp_path):
    with store_url(kind, tmp_path) as url:
        eng = db.make_engine(url)
        try:
            assert db.current_revision(eng) is None
            db.upgrade(eng)
            assert db.current_revision(eng) == db.head_revision() == "0001"
            assert _diff(eng) == []
            db.upgrade(eng)  # idempotent at head
            db.downgrade(eng)
            left = set(sa.inspect(eng).get_table_names()) - {"alembic_version"}
            assert left == set()
        finally:
            eng.dispose()


@pytest.mark.parametrize("kind", backends())
def test_a_store_made_before_the_migrations_keeps_its_records(kind, tmp_path):
    with store_url(kind, tmp_path) as url:
        old = CloudStore(url)
        recs = day_records("farm-a", hours=3, twin=False)
        assert sum(old.ingest_many(list(recs))) == len(recs)
        ack = old.ack_for("farm-a")
        old.close()
        eng = db.make_engine(url)
        try:
            db.upgrade(eng)
            # the ingester's own DDL says DOUBLE PRECISION, which SQLite reflects as REAL where the
            # migrations' Float(53) reflects as FLOAT: both are SQLite's one 8-byte REAL storage class
            rest = [
                d
                for d in _diff(eng)
                if not (kind == "sqlite" and d[0][0] == "modify_type" and d[0][2:4] == ("records", "t"))
            ]
            assert rest == []
            again = CloudStore(url)
            assert again.count("farm-a") == len(recs) and again.ack_for("farm-a") == ack
            again.close()
        finally:
            eng.dispose()
