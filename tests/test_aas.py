"""The farms' Asset Administration Shells (cloud/aas, docs/aas.md), checked by two
checkers that are not ours: IDTA's aas-test-engines 1.0.3 (metamodel 3.0.1 and the
Digital Nameplate 2.0 template on the AASX, JSON and XML files; the Part 2 API 3.0.3
read profiles of the shell and submodel repositories on the running service) and
aas-core3.0's verification (the metamodel's constraints). Also: the blueprint survives
export -> onboard, the API serves the store's live values, reads need credentials unless
configured public, and the command line answers bad input with one line and exit 2."""

from __future__ import annotations

import base64
import io
import json
import zipfile

import httpx
import pytest
from typer.testing import CliRunner

from flocktwin.cli import app
from flocktwin.cloud import readings
from flocktwin.cloud.aas import ids, package
from flocktwin.cloud.aas.build import build
from flocktwin.cloud.aas.facts import Endpoints, from_design, from_service, thi_broiler, wet_bulb_stull
from flocktwin.config import load_preset
from test_cloud_support import day_records, feed, make_service

PW = "correct-horse-1"
FARMS = ("farm-a", "farm-b")


def b64(s: str) -> str:
    return base64.urlsafe_b64encode(s.encode()).decode().rstrip("=")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A cloud with two farms (3 h of records each, farm-a with its twin), serving HTTP."""
    path = tmp_path_factory.mktemp("aas") / "cloud.db"
    svc = make_service(str(path), aas_public_read=True)
    assert feed(svc, day_records("farm-a", hours=3)) > 0
    assert feed(svc, day_records("farm-b", hours=3, twin=False)) > 0
    svc.ensure_admin(PW)
    svc.start()
    client = httpx.Client(base_url=svc.url, timeout=30)
    yield svc, client, path
    client.close()
    svc.stop()


def _aases(svc) -> list:
    with svc.engine.connect() as conn:
        return [build(from_service(svc, conn, f, Endpoints(cloud_url=svc.url))) for f in FARMS]


# ------------------------------------------------------------------ files
def test_files_pass_the_idta_test_engine_and_aas_core(env):
    from aas_core3 import jsonization, verification, xmlization
    from aas_test_engines import file as tef

    svc, _, _ = env
    aases = _aases(svc)[:1]  # one farm: the engine takes ~1 s per format and shell here
    data = {fmt: package.to_bytes(aases, fmt) for fmt in package.FORMATS}
    results = {
        "aasx": tef.check_aasx_file(io.BytesIO(data["aasx"])),
        "json": tef.check_json_file(io.StringIO(data["json"].decode())),
        "xml": tef.check_xml_file(io.BytesIO(data["xml"])),
    }
    for fmt, r in results.items():
        lines = "\n".join(r.to_lines())
        assert r.ok(), f"{fmt}: {lines[-2000:]}"
        # the nameplate of each farm is checked against IDTA's Digital Nameplate 2.0 template
        assert lines.count("Template: DigitalNameplate") == 1, fmt
    # the package holds the supplementary files the File elements point to
    names = zipfile.ZipFile(io.BytesIO(data["aasx"])).namelist()
    assert "aasx/files/flocktwin-logo.svg" in names and "aasx/files/farm_farm_a-blueprint.json" in names
    # a second, independent checker: aas-core3.0's verification of every constraint
    env_json = jsonization.environment_from_jsonable(json.loads(data["json"]))
    assert [str(e) for e in verification.verify(env_json)] == []
    env_xml = xmlization.environment_from_str(data["xml"].decode())
    assert [str(e) for e in verification.verify(env_xml)] == []
    assert len(env_xml.submodels) == len(env_json.submodels) == 6


def test_blueprint_round_trip_export_onboard(tmp_path):
    # a blueprint that differs from the default in every group the onboarding must carry
    base = load_preset("curtain").design_view()
    design = base.model_copy(
        update={
            "name": "north-barn",
            "geometry": base.geometry.model_copy(update={"length_m": 152.4, "n_zones": 8}),
            "flock": base.flock.model_copy(update={"birds_placed": 31_250, "lighting": [(0, 1.0), (7, 6.0)]}),
        }
    )
    out = tmp_path / "north.aasx"
    package.write([build(from_design("north-1", design, name="North farm"))], out)
    svc = make_service(str(tmp_path / "c.db"))
    try:
        found = package.onboard(svc, out)
        assert [(f.farm, f.name) for f in found] == [("north-1", "North farm")]
        svc.forget_design("north-1")
        assert svc.design("north-1") == design  # the store's blueprint, read back from the database
    finally:
        svc.stop()
    # a package without a TechnicalData submodel is refused with one line naming it
    a = build(from_design("x-1", design))
    a.submodels = [sm for sm in a.submodels if sm.id_short != "TechnicalData"]
    a.shell.submodel = {r for r in a.shell.submodel if not r.key[0].value.endswith("TechnicalData")}
    bad = tmp_path / "bad.aasx"
    package.write([a], bad)
    store, _ = package.read_aasx(bad)
    with pytest.raises(package.PackageError, match="no TechnicalData submodel"):
        package.farms_in(store)


# ------------------------------------------------------------------ the API
def _counts(node: dict, out: dict) -> dict:
    for key in ("Positive", "Negative"):
        if node["m"].startswith(f"{key} tests passed: "):
            a, b = node["m"].split(": ")[1].split(" / ")
            out[key] = (int(a), int(b))
    for sub in node["s"]:
        _counts(sub, out)
    return out


def test_api_passes_the_idta_server_suites(env):
    """Every positive and negative test of the two read profiles (SSP-002) passes; the
    engine's warnings are element types the first submodel does not have. The engine runs as
    its command line, the two suites side by side (in this process it would share the GIL
    with the server)."""
    import subprocess
    import sys

    svc, _, _ = env
    suites = (
        "AssetAdministrationShellRepositoryServiceSpecification/SSP-002",
        "SubmodelRepositoryServiceSpecification/SSP-002",
    )
    cmd = [sys.executable, "-m", "aas_test_engines", "check_server", f"{svc.url}/api/v3.0"]
    procs = [subprocess.Popen([*cmd, s, "--output", "json"], stdout=subprocess.PIPE, text=True) for s in suites]
    counts = {}
    for s, p in zip(suites, procs, strict=True):
        out, _ = p.communicate(timeout=120)
        tree = json.loads(out)
        assert p.returncode == 0, json.dumps(tree)[-3000:]
        counts[s.split("/")[0]] = _counts(tree, {})
    # (passed, run) of aas-test-engines 1.0.3: all of them
    assert counts == {
        "AssetAdministrationShellRepositoryServiceSpecification": {"Positive": (78, 78), "Negative": (34, 34)},
        "SubmodelRepositoryServiceSpecification": {"Positive": (74, 74), "Negative": (32, 32)},
    }


def test_api_serves_live_values_and_needs_credentials(env):
    svc, c, _ = env
    sm = b64(ids.submodel_id("farm-a", "HealthAndWelfare"))
    r = c.get(f"/api/v3.0/submodels/{sm}/submodel-elements/AirTemperature/$value")
    assert r.status_code == 200
    with svc.engine.connect() as conn:
        raw = readings.raw_latest(conn, "farm-a")
    # the independent reference: the mean of the latest snapshot's air temperatures in the store
    assert r.json()["AirTemperature"] == pytest.approx(readings.group_mean(raw.values, "temp_"), abs=1e-9)
    # a new hour of records shows at once (the repository is rebuilt when a record arrives)
    assert feed(svc, day_records("farm-a", hours=4)) > 0
    with svc.engine.connect() as conn:
        raw2 = readings.raw_latest(conn, "farm-a")
    assert raw2.t > raw.t
    r = c.get(f"/api/v3.0/submodels/{sm}/submodel-elements/AirTemperature/$value")
    assert r.json()["AirTemperature"] == pytest.approx(readings.group_mean(raw2.values, "temp_"), abs=1e-9)
    # the blueprint served equals the store's, and the File's bytes are the blueprint JSON
    doc = b64(ids.submodel_id("farm-a", "Documentation"))
    att = c.get(f"/api/v3.0/submodels/{doc}/submodel-elements/Document01.DocumentVersion.DigitalFile/attachment")
    assert att.status_code == 200 and json.loads(att.content) == svc.design("farm-a").model_dump(mode="json")
    # /serialization as AASX and as XML: one shell with its six submodels, valid for aas-core3.0
    from aas_core3 import verification, xmlization

    q = {"aasIds": b64(ids.shell_id("farm-a"))}
    x = c.get("/api/v3.0/serialization", params=q, headers={"Accept": "application/xml"})
    env_xml = xmlization.environment_from_str(x.text)
    assert len(env_xml.submodels) == 6 and [str(e) for e in verification.verify(env_xml)] == []
    pk = c.get(
        "/api/v3.0/serialization", params=q, headers={"Accept": "application/asset-administration-shell-package+xml"}
    )
    assert (
        zipfile.is_zipfile(io.BytesIO(pk.content))
        and "aasx/data.json" in zipfile.ZipFile(io.BytesIO(pk.content)).namelist()
    )
    # paging: one shell per page, the cursor leads to the other
    p1 = c.get("/api/v3.0/shells", params={"limit": 1}).json()
    p2 = c.get("/api/v3.0/shells", params={"limit": 1, "cursor": p1["paging_metadata"]["cursor"]}).json()
    assert [s["id"] for s in p1["result"] + p2["result"]] == [ids.shell_id(f) for f in FARMS]
    assert "cursor" not in p2["paging_metadata"]
    # without aas_public_read, reads need a token, which shows the user's farms
    svc.settings = svc.settings.model_copy(update={"aas_public_read": False})
    try:
        r = c.get("/api/v3.0/shells")
        assert r.status_code == 401 and r.json()["messages"][0]["messageType"] == "Error"
        tok = c.post("/api/v1/token", data={"username": "admin", "password": PW}).json()["access_token"]
        r = c.get("/api/v3.0/shells", headers={"Authorization": f"Bearer {tok}"})
        assert r.status_code == 200 and len(r.json()["result"]) == 2
    finally:
        svc.settings = svc.settings.model_copy(update={"aas_public_read": True})
    # bad ids and parameters are 400, unknown ones 404, both in the spec's Result form
    assert c.get("/api/v3.0/shells/invalid-base64url=====").status_code == 400
    assert c.get(f"/api/v3.0/shells/{b64('urn:nope')}").status_code == 404
    assert c.get("/api/v3.0/submodels", params={"limit": 0}).status_code == 400


def test_thi_against_published_values():
    # Stull (2011), J. Appl. Meteor. Climatol. 50:2267: 20 °C at 50 % RH -> 13.7 °C wet bulb
    # (the paper's worked example); tolerance 0.05 K: the example is given to 0.1 K
    assert wet_bulb_stull(20.0, 50.0) == pytest.approx(13.7, abs=0.05)
    # Tao & Xin (2003): THI = 0.85 t_db + 0.15 t_wb
    assert thi_broiler(20.0, 50.0) == pytest.approx(0.85 * 20.0 + 0.15 * 13.7, abs=0.01)


# ------------------------------------------------------------------ the command line
def test_cli_export_and_onboard(env, tmp_path):
    _, _, store = env
    runner = CliRunner()
    out = tmp_path / "farm-a.json"
    r = runner.invoke(app, ["aas", "export", "--farm", "farm-a", "--store", str(store), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads(out.read_text())["assetAdministrationShells"][0]["id"] == ids.shell_id("farm-a")
    r = runner.invoke(app, ["aas", "export", "--farm", "f9", "--preset", "default", "--out", str(tmp_path / "f9.aasx")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["aas", "onboard", str(tmp_path / "f9.aasx"), "--store", str(tmp_path / "new.db")])
    assert r.exit_code == 0 and "farm 'f9'" in r.output
    for args, needle in (
        (["--farm", "nosuch", "--store", str(store), "--out", str(tmp_path / "x.aasx")], "no farm 'nosuch'"),
        (["--farm", "f", "--store", str(tmp_path / "none.db"), "--out", str(tmp_path / "x.aasx")], "no store"),
        (["--farm", "f", "--preset", "default", "--out", str(tmp_path / "x.txt"), "--format", "csv"], "--format"),
    ):
        r = runner.invoke(app, ["aas", "export", *args])
        assert r.exit_code == 2 and needle in r.output and "Traceback" not in r.output, r.output
    r = runner.invoke(app, ["aas", "onboard", str(out), "--store", str(tmp_path / "y.db")])
    assert r.exit_code == 2 and "not an AASX package" in r.output
    # flocktwin cloud --onboard: into the running service, and a bad package stops it with exit 2
    import typer

    from flocktwin.cli.aas import onboard_packages

    svc2 = make_service(str(tmp_path / "z.db"))
    onboard_packages(svc2, [tmp_path / "f9.aasx"])
    assert svc2.design("f9") == load_preset("default").design_view()
    with pytest.raises(typer.Exit) as exc:
        onboard_packages(svc2, [out])
    assert exc.value.exit_code == 2
