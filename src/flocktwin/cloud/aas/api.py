"""The AAS API of the cloud (IDTA-01002-3-0, Part 2 v3.0): the read operations of the
Asset Administration Shell Repository and Submodel Repository service profiles (SSP-002),
mounted at ``/api/v3.0`` (cloud/app.py).

Identifiers in paths and queries are base64url-encoded (without padding); lists are paged
with ``limit`` and an opaque ``cursor`` (``paging_metadata.cursor`` of the previous page);
errors are the spec's ``Result`` (``{"messages": [...]}``) with 400 for a bad parameter,
401 without credentials, 404 for an unknown or invisible id. Values are live: every request
reads the store: a repository is rebuilt when a record, a farm or an alert changed, and
at least every CACHE_S (the flock's age and the link state move with the clock).

Access: a bearer token of ``/api/v1/token`` (or the dashboard's session cookie) shows the
shells of the user's farms; without credentials the API answers 401, unless the service is
configured with ``aas_public_read = true``, where anonymous requests read every farm's
shell (for an AAS browser or the IDTA test engine on a trusted network; docs/aas.md).
"""

from __future__ import annotations

import base64
import binascii
import datetime as dt
import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from flocktwin.cloud.aas import ids
from flocktwin.cloud.aas import views as V
from flocktwin.cloud.aas.views import PathError

PREFIX = "https://admin-shell.io/aas/API/3/0/"
PROFILES = [
    PREFIX + "AssetAdministrationShellRepositoryServiceSpecification/SSP-002",
    PREFIX + "SubmodelRepositoryServiceSpecification/SSP-002",
]
CACHE_S = 10.0  # an unchanged repository is still rebuilt after this long (the flock's age, link state) [s]

router = APIRouter(tags=["aas"])


class AasError(Exception):
    def __init__(self, status: int, text: str) -> None:
        super().__init__(text)
        self.status = status


def _result(status: int, text: str) -> JSONResponse:
    now = dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    msg = {"code": str(status), "messageType": "Error", "text": text, "timestamp": now}
    return JSONResponse({"messages": [msg]}, status_code=status)


def b64decode(s: str, what: str) -> str:
    """base64url (padding optional) -> text; AasError 400 naming ``what``."""
    try:
        raw = base64.urlsafe_b64decode(s + "=" * (-len(s) % 4))
        if base64.urlsafe_b64encode(raw).decode().rstrip("=") != s.rstrip("="):
            raise ValueError("not canonical")
        return raw.decode("utf-8")
    except (binascii.Error, ValueError, UnicodeDecodeError) as exc:
        raise AasError(400, f"{what} {s!r} is not base64url-encoded UTF-8") from exc


def b64encode(s: str) -> str:
    return base64.urlsafe_b64encode(s.encode()).decode().rstrip("=")


# ------------------------------------------------------------------ the repository
@dataclass
class Repo:
    """The JSON form of every visible shell and submodel, built once from the store."""

    shells: list[dict[str, Any]] = field(default_factory=list)
    submodels: dict[str, dict[str, Any]] = field(default_factory=dict)
    concepts: list[dict[str, Any]] = field(default_factory=list)
    files: dict[str, tuple[bytes, str]] = field(default_factory=dict)
    facts: list[Any] = field(default_factory=list)

    def shell(self, aas_id: str) -> dict[str, Any]:
        for s in self.shells:
            if s["id"] == aas_id:
                return s
        raise AasError(404, f"no shell {aas_id!r}")

    def submodel(self, sm_id: str, shell: dict[str, Any] | None = None) -> dict[str, Any]:
        sm = self.submodels.get(sm_id)
        if sm is None or (shell is not None and sm_id not in _refs(shell)):
            raise AasError(404, f"no submodel {sm_id!r}" + ("" if shell is None else f" in shell {shell['id']!r}"))
        return sm


def _refs(shell: dict[str, Any]) -> list[str]:
    return [r["keys"][0]["value"] for r in shell.get("submodels", [])]


def _json(obj: Any) -> Any:
    from basyx.aas.adapter.json import AASToJsonEncoder

    return json.loads(json.dumps(obj, cls=AASToJsonEncoder))


@dataclass
class _Static:
    """What changes only with a farm's blueprint, name or endpoints: built once."""

    shell: dict[str, Any]
    submodels: list[dict[str, Any]]
    interfaces: dict[str, Any]
    concepts: list[dict[str, Any]]
    files: dict[str, tuple[bytes, str]]


def _static(facts: Any) -> _Static:
    from flocktwin.cloud.aas.build import DYNAMIC, SUBMODELS, build

    a = build(facts)
    sh = _json(a.shell)
    order = {f"{sh['id']}:sm:{n}": i for i, n in enumerate(SUBMODELS)}  # BaSyx keeps the refs in a set
    sh["submodels"] = sorted(sh.get("submodels", []), key=lambda r: order.get(r["keys"][0]["value"], 99))
    sms = [_json(sm) for sm in a.submodels]
    dtc = next(sm for sm in sms if sm["idShort"] == "DigitalTwinConfiguration")
    aid = next(e for e in dtc["submodelElements"] if e["idShort"] == "AssetInterfacesDescription")
    return _Static(sh, [sm for sm in sms if sm["idShort"] not in DYNAMIC], aid, [_json(c) for c in a.concepts], a.files)


def build_repo(svc: Any, farm_ids: list[str], base_url: str, statics: dict[Any, _Static] | None = None) -> Repo:
    """The shells of ``farm_ids`` as the store holds them now (``statics``: a cache of the
    parts that change only with the blueprint, the name or the endpoints)."""
    from flocktwin.cloud.aas.build import dynamic_submodels
    from flocktwin.cloud.aas.facts import Endpoints, from_service

    statics = {} if statics is None else statics
    s = svc.settings
    ep = Endpoints(cloud_url=base_url, mqtt=f"mqtt://{s.broker}" if s.broker else Endpoints.mqtt)
    repo = Repo()
    seen: set[str] = set()
    with svc.engine.connect() as conn:
        for farm in farm_ids:
            facts = from_service(svc, conn, farm, ep)
            if facts is None:
                continue
            key = (farm, facts.name, facts.design.model_dump_json(), ep, facts.registered, tuple(facts.signals))
            st = statics.get(key)
            if st is None:
                st = statics[key] = _static(facts)
            repo.facts.append(facts)
            repo.shells.append(st.shell)
            dyn = [_json(sm) for sm in dynamic_submodels(facts)]
            dyn[-1]["submodelElements"].append(st.interfaces)
            by_name = {sm["idShort"]: sm for sm in [*st.submodels, *dyn]}
            for ref in _refs(st.shell):
                sm = by_name[ref.rsplit(":", 1)[-1]]
                repo.submodels[sm["id"]] = sm
            for cd in st.concepts:
                if cd["id"] not in seen:
                    seen.add(cd["id"])
                    repo.concepts.append(cd)
            repo.files.update(st.files)
    return repo


_lock = threading.Lock()


def _repo(request: Request, farms: list[str]) -> Repo:
    """The repository of ``farms``: reused while nothing it shows has changed (no new record,
    farm or alert change) and it is younger than CACHE_S, else rebuilt from the store."""
    from flocktwin.cloud import alerts
    from flocktwin.cloud.farms import list_farms

    state = request.app.state
    svc = state.service
    with svc.engine.connect() as conn:
        rows = list_farms(conn, frozenset(farms))
        n_open = alerts.open_counts(conn)
    key = tuple(
        (r["id"], r["name"], r["last_record_t"], svc.last_contact(r), svc.link_state(r), n_open.get(r["id"], 0))
        for r in rows
    )
    with _lock:
        cache = getattr(state, "aas_cache", None)
        if cache is None:
            cache = state.aas_cache = {}
        hit = cache.get(key)
        if hit is not None and time.monotonic() - hit[0] < CACHE_S:
            return hit[1]
    statics = getattr(state, "aas_static", None)
    if statics is None:
        statics = state.aas_static = {}
    repo = build_repo(svc, farms, str(request.base_url).rstrip("/"), statics)
    with _lock:
        cache.clear()  # one entry is enough: it serves every request until something changes
        cache[key] = (time.monotonic(), repo)
    return repo


def _visible(request: Request) -> list[str]:
    """The farms the request may read (AasError 401 without credentials, unless public)."""
    from flocktwin.cloud import farms
    from flocktwin.cloud.api.deps import user_of
    from flocktwin.cloud.auth import AuthError

    svc = request.app.state.service
    auth = request.headers.get("authorization", "")
    token = auth[7:].strip() if auth.lower().startswith("bearer ") else None
    if token or request.cookies.get("flocktwin_session"):
        try:
            who = user_of(request, token)
        except AuthError as exc:
            raise AasError(401, str(exc)) from exc
        ids = None if who.all_farms else who.farms
    elif svc.settings.aas_public_read:
        ids = None
    else:
        raise AasError(401, "not authenticated: send 'Authorization: Bearer <token>' (POST /api/v1/token)")
    with svc.engine.connect() as conn:
        return [f["id"] for f in farms.list_farms(conn, ids)]


# ------------------------------------------------------------------ query parameters
def _one(q: Any, name: str, allowed: tuple[str, ...], default: str) -> str:
    v = q.get(name)
    if v is None:
        return default
    if v not in allowed:
        raise AasError(400, f"{name}={v!r}: one of {', '.join(allowed)}")
    return v


def _page(items: list[Any], q: Any) -> dict[str, Any]:
    start, limit = 0, None
    if q.get("limit") is not None:
        try:
            limit = int(q["limit"])
        except ValueError:
            limit = 0
        if limit < 1:
            raise AasError(400, f"limit={q['limit']!r}: a positive integer")
    if q.get("cursor") is not None:
        raw = b64decode(q["cursor"], "cursor")
        if not raw.isdigit():
            raise AasError(400, f"cursor {q['cursor']!r} was not given by this server")
        start = int(raw)
    end = len(items) if limit is None else min(start + limit, len(items))
    meta: dict[str, Any] = {}
    if end < len(items):
        meta["cursor"] = b64encode(str(end))
    return {"paging_metadata": meta, "result": items[start:end]}


def _bool(q: Any, name: str, default: bool) -> bool:
    v = q.get(name)
    if v is None:
        return default
    if v.lower() not in ("true", "false"):
        raise AasError(400, f"{name}={v!r}: true or false")
    return v.lower() == "true"


def _asset_ids(q: Any) -> list[tuple[str, str]]:
    out = []
    for raw in q.getlist("assetIds"):
        try:
            d = json.loads(b64decode(raw, "assetIds"))
            out.append((str(d["name"]), str(d["value"])))
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise AasError(400, f"assetIds {raw!r}: base64url of a SpecificAssetId {{name, value}}") from exc
    return out


def _has_asset(shell: dict[str, Any], name: str, value: str) -> bool:
    info = shell.get("assetInformation", {})
    if name == "globalAssetId":
        return info.get("globalAssetId") == value
    return any(a.get("name") == name and a.get("value") == value for a in info.get("specificAssetIds", []))


def _shell_ref(shell: dict[str, Any]) -> dict[str, Any]:
    return {"type": "ModelReference", "keys": [{"type": "AssetAdministrationShell", "value": shell["id"]}]}


def _sm_ref(sm: dict[str, Any]) -> dict[str, Any]:
    return {"type": "ModelReference", "keys": [{"type": "Submodel", "value": sm["id"]}]}


# ------------------------------------------------------------------ operations
def _submodel_op(repo: Repo, sm: dict[str, Any], rest: list[str], q: Any) -> Any:
    """Everything under ``/submodels/{id}``: ``rest`` is the path after it."""
    level = _one(q, "level", ("core", "deep"), "deep")
    extent = _one(q, "extent", ("withBlobValue", "withoutBlobValue"), "withoutBlobValue")
    elements = sm.get("submodelElements", [])
    if not rest:
        return V.shaped(sm, level, extent, "submodelElements")
    head = rest[0]
    if len(rest) == 1 and head in ("$metadata", "$value", "$reference", "$path"):
        return {
            "$metadata": lambda: V.metadata(sm),
            "$value": lambda: V.submodel_value(V.shaped(sm, level, extent, "submodelElements")),
            "$reference": lambda: _sm_ref(sm),
            "$path": lambda: V.paths(elements, level=level),
        }[head]()
    if head != "submodel-elements":
        raise AasError(404, f"no operation {'/'.join(rest)!r}")
    if len(rest) == 1 or (len(rest) == 2 and rest[1].startswith("$")):
        op = rest[1] if len(rest) == 2 else ""
        if op == "$path":
            return _page(V.paths(elements, level=level), q)
        shaped = [V.shaped(e, level, extent) for e in elements]
        if op == "":
            return _page(shaped, q)
        if op == "$metadata":
            return _page([V.metadata(e) for e in elements if e.get("modelType") not in V.NO_VALUE], q)
        if op == "$value":
            return _page([{e["idShort"]: V.value_of(e)} for e in shaped if e.get("modelType") not in V.NO_VALUE], q)
        if op == "$reference":
            return _page([V.reference(sm["id"], [e]) for e in elements], q)
        raise AasError(404, f"no operation {op!r}")
    path, op = rest[1], (rest[2] if len(rest) > 2 else "")
    if len(rest) > 3:
        raise AasError(404, f"no operation {'/'.join(rest)!r}")
    try:
        el, chain = V.find(elements, path)
    except PathError as exc:
        raise AasError(400 if exc.bad else 404, str(exc)) from exc
    try:
        if op == "":
            return V.shaped(el, level, extent)
        if op == "$metadata":
            return V.metadata(el)
        if op == "$value":
            v = V.value_of(V.shaped(el, level, extent))
            return {el["idShort"]: v} if "idShort" in el else v  # a list's items have no idShort
        if op == "$reference":
            return V.reference(sm["id"], chain)
        if op == "$path":
            if el.get("modelType") not in V.PATH_TYPES:
                raise AasError(400, f"a {el.get('modelType')} has no $path serialisation")
            return [path, *V.paths(V.children(el), path, level, el.get("modelType") == "SubmodelElementList")]
        if op == "attachment":
            if el.get("modelType") != "File" or not el.get("value"):
                raise AasError(404, f"{path!r} is not a File with content")
            data = repo.files.get(el["value"])
            if data is None:
                raise AasError(404, f"no attachment {el['value']!r}")
            return Response(data[0], media_type=el.get("contentType") or data[1])
    except ValueError as exc:
        raise AasError(400, str(exc)) from exc
    raise AasError(404, f"no operation {op!r}")


def _submodels_op(repo: Repo, rest: list[str], q: Any, shell: dict[str, Any] | None) -> Any:
    """``/submodels...`` of the repository (``shell``: only that shell's submodels)."""
    if rest and not rest[0].startswith("$"):
        sm = repo.submodel(b64decode(rest[0], "submodel id"), shell)
        return _submodel_op(repo, sm, rest[1:], q)
    level = _one(q, "level", ("core", "deep"), "deep")
    extent = _one(q, "extent", ("withBlobValue", "withoutBlobValue"), "withoutBlobValue")
    sms = list(repo.submodels.values()) if shell is None else [repo.submodel(i) for i in _refs(shell)]
    if q.get("semanticId") is not None:
        sid = b64decode(q["semanticId"], "semanticId")
        sms = [s for s in sms if any(k["value"] == sid for k in s.get("semanticId", {}).get("keys", []))]
    if q.get("idShort") is not None:
        sms = [s for s in sms if s.get("idShort") == q["idShort"]]
    op = rest[0] if rest else ""
    if len(rest) > 1:
        raise AasError(404, f"no operation {'/'.join(rest)!r}")
    if op == "":
        return _page([V.shaped(s, level, extent, "submodelElements") for s in sms], q)
    if op == "$metadata":
        return _page([V.metadata(s) for s in sms], q)
    if op == "$value":
        return _page([V.submodel_value(V.shaped(s, level, extent, "submodelElements")) for s in sms], q)
    if op == "$reference":
        return _page([_sm_ref(s) for s in sms], q)
    if op == "$path":
        return _page([p for s in sms for p in V.paths(s.get("submodelElements", []), level=level)], q)
    raise AasError(404, f"no operation {op!r}")


def _shells_op(repo: Repo, rest: list[str], q: Any) -> Any:
    if not rest or rest == ["$reference"]:
        shells = repo.shells
        if q.get("idShort") is not None:
            shells = [s for s in shells if s.get("idShort") == q["idShort"]]
        for name, value in _asset_ids(q):
            shells = [s for s in shells if _has_asset(s, name, value)]
        return _page(shells if not rest else [_shell_ref(s) for s in shells], q)
    shell = repo.shell(b64decode(rest[0], "shell id"))
    tail = rest[1:]
    if not tail:
        return shell
    if tail == ["$reference"]:
        return _shell_ref(shell)
    if tail == ["asset-information"]:
        return shell["assetInformation"]
    if tail == ["asset-information", "thumbnail"]:
        raise AasError(404, "this shell has no thumbnail")
    if tail == ["submodel-refs"]:
        return _page(shell.get("submodels", []), q)
    if tail[0] == "submodels" and len(tail) > 1:
        return _submodels_op(repo, tail[1:], q, shell)
    raise AasError(404, f"no operation {'/'.join(rest)!r}")


def _serialization(repo: Repo, q: Any, accept: str) -> Any:
    from flocktwin.cloud.aas import package

    aas_ids = [b64decode(v, "aasIds") for v in q.getlist("aasIds")]
    sm_ids = [b64decode(v, "submodelIds") for v in q.getlist("submodelIds")]
    with_cds = _bool(q, "includeConceptDescriptions", True)
    if "aasx" in accept or "package" in accept or "xml" in accept:
        from flocktwin.cloud.aas.build import build

        sel = [build(f) for f in repo.facts if not aas_ids or ids.shell_id(f.farm) in aas_ids]
        fmt = "xml" if "xml" in accept and "package" not in accept else "aasx"
        media = "application/xml" if fmt == "xml" else "application/asset-administration-shell-package+xml"
        return Response(package.to_bytes(sel, fmt), media_type=media)  # type: ignore[arg-type]
    shells = [s for s in repo.shells if s["id"] in aas_ids] if aas_ids else list(repo.shells)
    if not sm_ids and aas_ids:
        sm_ids = [i for s in shells for i in _refs(s)]
    sms = [repo.submodels[i] for i in sm_ids if i in repo.submodels] if sm_ids else list(repo.submodels.values())
    env: dict[str, Any] = {}
    if shells:
        env["assetAdministrationShells"] = shells
    if sms:
        env["submodels"] = sms
    if with_cds and repo.concepts:
        env["conceptDescriptions"] = repo.concepts
    return env


def dispatch(request: Request, path: str) -> Any:
    """The answer to ``GET /api/v3.0/<path>`` (AasError for a request that cannot be answered)."""
    q = request.query_params
    parts = [p for p in path.split("/") if p]
    if not parts:
        return {"profiles": PROFILES}
    if parts == ["description"]:
        return {"profiles": PROFILES}
    if parts[0] not in ("shells", "submodels", "serialization"):
        raise AasError(404, f"no operation {path!r} (see /api/v3.0/description)")
    repo = _repo(request, _visible(request))
    if parts[0] == "shells":
        return _shells_op(repo, parts[1:], q)
    if parts[0] == "submodels":
        return _submodels_op(repo, parts[1:], q, None)
    if len(parts) == 1:
        return _serialization(repo, q, request.headers.get("accept", ""))
    raise AasError(404, f"no operation {path!r}")


@router.get("", include_in_schema=False)
@router.get("/{path:path}", summary="AAS Part 2 read operations (shell and submodel repositories)")
def aas_get(request: Request, path: str = "") -> Any:
    """The IDTA Part 2 (v3.0) read operations of the shell and submodel repositories:
    ``/shells``, ``/shells/{aasId}[/$reference|/asset-information|/submodel-refs|/submodels/…]``,
    ``/submodels[/$metadata|/$value|/$reference|/$path]``,
    ``/submodels/{submodelId}[/$metadata|/$value|/$reference|/$path]``,
    ``/submodels/{submodelId}/submodel-elements[/{idShortPath}][/$metadata|/$value|/$reference|/$path|/attachment]``,
    ``/serialization`` and ``/description``. Ids are base64url-encoded; see docs/aas.md."""
    try:
        out = dispatch(request, path)
    except AasError as exc:
        return _result(exc.status, str(exc))
    if isinstance(out, Response):
        return out
    return JSONResponse(out)
