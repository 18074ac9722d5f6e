"""Cloud store: idempotent writes and durable watermarks, on SQLite (embedded default)
and on the real PostgreSQL under CI (CI=true: must not skip)."""

import os
import uuid

import numpy as np
import pytest

from flocktwin.cloud.store import CloudStore
from flocktwin.edge.protocol import Event, decode, encode

PG_URL = os.environ.get("FLOCKTWIN_PG_URL", "postgresql://postgres@127.0.0.1:5432/test")


def _backends():
    out = ["sqlite"]
    if os.environ.get("CI"):
        out.append("postgresql")  # under CI the real service is required
    else:
        try:
            import psycopg

            psycopg.connect(PG_URL, connect_timeout=2).close()
            out.append("postgresql")
        except Exception:
            pass
    return out


@pytest.fixture(params=_backends())
def store(request, tmp_path):
    prefix = f"t{uuid.uuid4().hex[:8]}_"
    url = str(tmp_path / "cloud.db") if request.param == "sqlite" else PG_URL
    s = CloudStore(url, prefix=prefix)
    yield s
    s.drop_tables()
    s.close()


def _ev(seq, stream="events"):
    return Event(farm="farm-a", stream=stream, seq=seq, t=float(seq), priority=1, code="X")


@pytest.mark.services
def test_idempotent_replay_and_watermark(store):
    rng = np.random.default_rng(0)
    order = list(rng.permutation(100)) + list(rng.integers(0, 100, 50))  # reordered, with duplicates
    new = sum(store.ingest(decode(encode(_ev(int(s))))) for s in order)
    assert new == 100 and store.count("farm-a") == 100
    ack = store.ack_for("farm-a")
    assert ack.watermarks == {"events": 99} and ack.sack == {}
    # a full replay changes nothing
    assert not any(store.ingest(_ev(s)) for s in range(100))
    assert store.count() == 100


@pytest.mark.services
def test_gap_is_reported_as_sack(store):
    for s in (0, 1, 2, 5, 6):
        store.ingest(_ev(s))
    ack = store.ack_for("farm-a")
    assert ack.watermarks["events"] == 2 and ack.sack["events"] == [5, 6]
    store.ingest(_ev(3))
    store.ingest(_ev(4))
    assert store.ack_for("farm-a").watermarks["events"] == 6


@pytest.mark.services
def test_watermark_survives_restart(store, tmp_path):
    for s in range(10):
        store.ingest(_ev(s))
    again = CloudStore(store.url, prefix=store.prefix)
    assert again.ack_for("farm-a").watermarks["events"] == 9
    again.close()
