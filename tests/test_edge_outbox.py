"""Durable outbox: write-before-send, delete-on-ack, kill -9 survival, overflow policy."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from flocktwin.edge.outbox import Outbox, OutboxFullError
from flocktwin.edge.protocol import Event, Kind, Receiver, decode, encode


def _builder(stream, priority=5):
    def build(seq):
        return encode(Event(farm="f", stream=stream, seq=seq, t=float(seq), priority=priority, code="X"))

    return build


def test_records_live_until_acked(tmp_path):
    ob = Outbox(tmp_path / "o.db")
    for _ in range(10):
        ob.put("events", 3, int(Kind.EVENT), 0.0, _builder("events", 3))
    assert ob.count() == 10 and ob.next_seq("events") == 10
    rcv = Receiver(farm="f")
    for r in ob.pending():
        m = decode(r.frame)
        if m.seq % 3:  # a lossy link delivers only some
            rcv.accept(r.stream, m.seq)
    ob.on_ack(rcv.ack())
    left = {decode(r.frame).seq for r in ob.pending()}
    # seq 0 was lost, so the watermark stays below it; SACKed records are gone anyway
    assert left == {0, 3, 6, 9}
    ob.close()
    ob2 = Outbox(tmp_path / "o.db")  # reopen: state is on disk
    assert ob2.count() == 4 and ob2.next_seq("events") == 10


def test_overflow_drops_lowest_priority_first_never_welfare(tmp_path):
    frame = _builder("h", 9)(0)
    ob = Outbox(tmp_path / "o.db", cap_bytes=20 * len(frame))
    for _ in range(15):
        ob.put("history", 9, int(Kind.HISTORY), 1.0, _builder("history", 9))
    for _ in range(10):
        ob.put("welfare", 0, int(Kind.EVENT), 2.0, _builder("welfare", 0))
    pr = [r.priority for r in ob.pending(limit=100)]
    assert pr.count(0) == 10 and pr.count(9) <= 10
    assert ob.dropped()[9] >= 5 and 0 not in ob.dropped()
    with pytest.raises(OutboxFullError):
        for _ in range(30):
            ob.put("welfare", 0, int(Kind.EVENT), 3.0, _builder("welfare", 0))
    assert sum(1 for r in ob.pending(limit=1000) if r.priority == 0) >= 10  # none dropped


def test_kill_9_loses_nothing(tmp_path):
    db = tmp_path / "o.db"
    code = textwrap.dedent(f"""
        import sys, time
        from flocktwin.edge.outbox import Outbox
        from flocktwin.edge.protocol import Event, Kind, encode
        ob = Outbox({str(db)!r})
        i = 0
        while True:
            s = ob.put("events", 2, int(Kind.EVENT), 0.0,
                       lambda seq: encode(Event(farm="f", stream="events", seq=seq, t=0.0, priority=2, code="X")))
            print(s, flush=True)
            i += 1
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    last = -1
    t0 = time.monotonic()
    while last < 200 and time.monotonic() - t0 < 60:
        line = p.stdout.readline()
        if line:
            last = int(line)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    ob = Outbox(db)
    seqs = sorted(decode(r.frame).seq for r in ob.iter_pending())
    # every record reported as committed is on disk, without gaps, and counting resumes
    assert seqs[: last + 1] == list(range(last + 1))
    assert seqs == list(range(len(seqs))) and ob.next_seq("events") == len(seqs)
