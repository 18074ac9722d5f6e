"""``flocktwin bench ingest --json`` runs end to end (the figures are measured by the
command itself, never asserted here: docs/development.md)."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from flocktwin.cli import app


def test_bench_ingest_reports_its_figures(tmp_path):
    r = CliRunner().invoke(app, ["bench", "ingest", "--farms", "2", "--hours", "1", "--store", str(tmp_path / "b.db"),
                                 "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    # one hour of an edge: hourly statistics, a history per signal (23) and a snapshot
    assert res["records"] == 2 * 25 and res["farms"] == 2 and res["records_per_s"] > 0
    assert res["request_errors"] == []
