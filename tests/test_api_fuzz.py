"""The cloud API fuzzed against its own OpenAPI schema (schemathesis, in process over
ASGI): no request, valid or not, may end in a 5xx. Every operation of /openapi.json gets
schemathesis' coverage phase (every boundary and invalid value the schema implies, and
methods it does not allow) and bounded, derandomized (seeded) fuzzing examples, with the
admin's token; half of the cases that name a farm are pointed at the farm with six
hours of simulated records, its flock and an open alert, so the handlers run on data, not
only into their 404."""

from __future__ import annotations

import collections

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from starlette.testclient import TestClient

from flocktwin.cloud import alerts, farms
from flocktwin.cloud.app import create_app
from test_cloud_support import DAY0, day_records, feed, make_service

PW = "correct-horse-1"
EXAMPLES = 6  # per operation: the file's budget is < 30 s on this 2-core machine
CASES: collections.Counter = collections.Counter()  # (method, path) -> cases sent


@pytest.fixture(scope="module")
def fuzz_env(tmp_path_factory):
    svc = make_service(str(tmp_path_factory.mktemp("fuzz") / "cloud.db"), token_ttl_s=3600.0)
    assert feed(svc, day_records("farm-a", hours=6)) > 0  # enough for every view; a day costs ~5 s here
    svc.ensure_admin(PW)
    with svc.tx() as conn:
        flock = farms.create_flock(conn, "farm-a", DAY0 - 21 * 86400.0, 20_000, "Ross 308", "flock 1")
        alert = alerts.insert_alert(conn, "farm-a", "NH3_HIGH", "high", "NH3 above 20 ppm", DAY0 + 3600.0, {},
                                    "rule", "fuzz-nh3")  # fmt: skip
    app = create_app(svc)
    with TestClient(app) as c:
        r = c.post("/api/v1/token", data={"username": "admin", "password": PW})  # every operation allowed
        assert r.status_code == 200, r.text
        token = r.json()["access_token"]
    yield app, token, {"farm": "farm-a", "flock_id": flock, "alert_id": alert}
    svc.engine.dispose()


# the schema the app serves at /openapi.json (made without a service: the routes' types
# alone); the cases go to the fixture's app over ASGI (schemathesis' lazy fixture loader
# reads a private pytest attribute that pytest 9 no longer has)
schema = schemathesis.openapi.from_dict(create_app(None).openapi())


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    derandomize=True,  # the same cases every run (the seed is the test's name)
    deadline=None,
    suppress_health_check=list(HealthCheck),
    print_blob=True,
)
def test_no_server_error(case, fuzz_env):
    app, token, real = fuzz_env
    key = (case.method.upper(), case.operation.path)
    CASES[key] += 1
    params = case.path_parameters
    # every other case on the farm with data (its flock and an open alert); not the scenario,
    # whose cloud-twin run (seconds per case, more on a cold numba cache) test_cloud_api covers
    if params and CASES[key] % 2 == 0 and not case.operation.path.endswith("/scenario"):
        params.update({k: v for k, v in real.items() if k in params})
    case.call_and_validate(app=app, headers={"Authorization": f"Bearer {token}"}, checks=[not_a_server_error])


def test_every_operation_was_fuzzed():
    """Runs after the fuzzing (file order): each operation got cases; prints the count."""
    ops = {(r.ok().method.upper(), r.ok().path) for r in schema.get_all_operations()}
    if not CASES:
        pytest.skip("run with test_no_server_error (e.g. the whole file)")
    assert ops <= set(CASES), sorted(ops - set(CASES))
    print(f"schemathesis: {len(ops)} operations, {sum(CASES.values())} cases, no 5xx")
