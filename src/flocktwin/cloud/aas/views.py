"""The Part 2 serialisations of one element tree, on the JSON form of the metamodel:
idShort paths, ``level``/``extent``, ``$metadata``, ``$value`` (value-only), ``$reference``
and ``$path`` (IDTA-01002-3-0, "Asset Administration Shell Part 2: API", sections 11 and 12)."""

from __future__ import annotations

import copy
import re
from typing import Any

CHILDREN = {
    "SubmodelElementCollection": "value",
    "SubmodelElementList": "value",
    "Entity": "statements",
    "AnnotatedRelationshipElement": "annotations",
}
NO_VALUE = ("Capability", "Operation")  # no value-only or metadata serialisation
PATH_TYPES = ("SubmodelElementCollection", "SubmodelElementList", "Entity")
_TOKEN = re.compile(r"([^.\[\]]+)|\[(\d+)\]")
_INT = ("xs:int", "xs:integer", "xs:long", "xs:short", "xs:byte", "xs:unsignedInt", "xs:unsignedLong",
        "xs:unsignedShort", "xs:unsignedByte", "xs:nonNegativeInteger", "xs:positiveInteger",
        "xs:nonPositiveInteger", "xs:negativeInteger")  # fmt: skip
_FLOAT = ("xs:double", "xs:float", "xs:decimal")


class PathError(LookupError):
    """An idShort path that names no element (404) or is malformed (400: ``bad``)."""

    def __init__(self, message: str, bad: bool = False) -> None:
        super().__init__(message)
        self.bad = bad


def parse_path(path: str) -> list[str | int]:
    """``"A.B[2].C"`` -> ``["A", "B", 2, "C"]``."""
    out: list[str | int] = []
    pos = 0
    for m in _TOKEN.finditer(path):
        gap = path[pos : m.start()]
        if gap not in ("", "."):
            raise PathError(f"malformed idShort path {path!r}", bad=True)
        out.append(m.group(1) if m.group(1) is not None else int(m.group(2)))
        pos = m.end()
    if not out or path[pos:]:
        raise PathError(f"malformed idShort path {path!r}", bad=True)
    return out


def find(elements: list[dict[str, Any]], path: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The element at ``path`` and the chain of elements leading to it (itself last)."""
    chain: list[dict[str, Any]] = []
    current: list[dict[str, Any]] = elements
    parent_type = "Submodel"
    for tok in parse_path(path):
        if isinstance(tok, int):
            if parent_type != "SubmodelElementList" or not 0 <= tok < len(current):
                raise PathError(f"no element at {path!r}")
            el = current[tok]
        else:
            el = next((e for e in current if e.get("idShort") == tok), None)  # type: ignore[assignment]
            if el is None or parent_type == "SubmodelElementList":
                raise PathError(f"no element at {path!r}")
        chain.append(el)
        parent_type = el.get("modelType", "")
        current = el.get(CHILDREN.get(parent_type, ""), []) or []
    return chain[-1], chain


def children(el: dict[str, Any]) -> list[dict[str, Any]]:
    return el.get(CHILDREN.get(el.get("modelType", ""), ""), []) or []


def shaped(obj: dict[str, Any], level: str, extent: str, key: str | None = None) -> dict[str, Any]:
    """A copy of a submodel or element for ``level`` (``core``: its children without theirs)
    and ``extent`` (``withoutBlobValue``: Blobs without their bytes); ``obj`` itself when
    neither changes it (callers never modify what they get)."""
    if level != "core" and (extent != "withoutBlobValue" or not _has_blob(obj)):
        return obj
    out = copy.deepcopy(obj)
    key = key or CHILDREN.get(out.get("modelType", ""), "")
    if level == "core":
        for c in out.get(key, []) or []:
            c.pop(CHILDREN.get(c.get("modelType", ""), "-"), None)
    if extent == "withoutBlobValue":
        _drop_blobs(out)
    return out


def _has_blob(el: Any) -> bool:
    if isinstance(el, dict):
        return el.get("modelType") == "Blob" or any(_has_blob(v) for v in el.values() if isinstance(v, list | dict))
    if isinstance(el, list):
        return any(_has_blob(v) for v in el)
    return False


def _drop_blobs(el: Any) -> None:
    if isinstance(el, dict):
        if el.get("modelType") == "Blob":
            el.pop("value", None)
        for v in el.values():
            _drop_blobs(v)
    elif isinstance(el, list):
        for v in el:
            _drop_blobs(v)


META_DROP = {
    "Submodel": ("submodelElements",),
    "Property": ("value", "valueId"),
    "MultiLanguageProperty": ("value", "valueId"),
    "Range": ("min", "max"),
    "File": ("value",),
    "Blob": ("value",),
    "ReferenceElement": ("value",),
    "RelationshipElement": ("first", "second"),
    "AnnotatedRelationshipElement": ("first", "second", "annotations"),
    "SubmodelElementCollection": ("value",),
    "SubmodelElementList": ("value",),
    "Entity": ("statements", "globalAssetId", "specificAssetIds"),
}


def metadata(obj: dict[str, Any]) -> dict[str, Any]:
    """``$metadata``: the object without its values (ValueError for Capability and Operation)."""
    t = obj.get("modelType", "")
    if t in NO_VALUE:
        raise ValueError(f"a {t} has no metadata serialisation")
    return {k: v for k, v in obj.items() if k not in META_DROP.get(t, ())}


def _typed(value: Any, vtype: str | None) -> Any:
    if value is None:
        return None
    if vtype in _FLOAT:
        return float(value)
    if vtype in _INT:
        return int(value)
    if vtype == "xs:boolean":
        return str(value).lower() in ("true", "1")
    return value


def value_of(el: dict[str, Any]) -> Any:
    """The value-only form of one element (ValueError for Capability and Operation)."""
    t = el.get("modelType", "")
    if t in NO_VALUE:
        raise ValueError(f"a {t} has no value-only serialisation")
    if t == "Property":
        return _typed(el.get("value"), el.get("valueType"))
    if t == "MultiLanguageProperty":
        return [{ls["language"]: ls["text"]} for ls in el.get("value", [])]
    if t == "Range":
        vt = el.get("valueType")
        return {k: _typed(el.get(k), vt) for k in ("min", "max") if k in el}
    if t in ("File", "Blob"):
        return {k: el[k] for k in ("contentType", "value") if k in el}
    if t == "ReferenceElement":
        return el.get("value")
    if t in ("RelationshipElement", "AnnotatedRelationshipElement"):
        out = {k: el[k] for k in ("first", "second") if k in el}
        if t == "AnnotatedRelationshipElement":
            out["annotations"] = [{a["idShort"]: value_of(a)} for a in el.get("annotations", [])]
        return out
    if t == "SubmodelElementCollection":
        return {c["idShort"]: value_of(c) for c in el.get("value", []) if c.get("modelType") not in NO_VALUE}
    if t == "SubmodelElementList":
        return [value_of(c) for c in el.get("value", []) if c.get("modelType") not in NO_VALUE]
    if t == "Entity":
        out = {
            "statements": {
                c["idShort"]: value_of(c) for c in el.get("statements", []) if c.get("modelType") not in NO_VALUE
            },
            "entityType": el.get("entityType"),
        }
        if "globalAssetId" in el:
            out["globalAssetId"] = el["globalAssetId"]
        return out
    if t == "BasicEventElement":
        return {"observed": el.get("observed")}
    return el.get("value")


def submodel_value(sm: dict[str, Any]) -> dict[str, Any]:
    return {e["idShort"]: value_of(e) for e in sm.get("submodelElements", []) if e.get("modelType") not in NO_VALUE}


def reference(submodel_id: str, chain: list[dict[str, Any]]) -> dict[str, Any]:
    """The ModelReference of an element (``chain``: its ancestors and itself)."""
    keys = [{"type": "Submodel", "value": submodel_id}]
    parent = "Submodel"
    siblings: list[dict[str, Any]] = []
    for el in chain:
        v = str(siblings.index(el)) if parent == "SubmodelElementList" else el["idShort"]
        keys.append({"type": el["modelType"], "value": v})
        parent, siblings = el["modelType"], children(el)
    return {"type": "ModelReference", "keys": keys}


def paths(elements: list[dict[str, Any]], prefix: str = "", level: str = "deep", in_list: bool = False) -> list[str]:
    """The idShort paths of ``elements`` and (``deep``) of everything below them."""
    out = []
    for i, el in enumerate(elements):
        p = f"{prefix}[{i}]" if in_list else (f"{prefix}.{el['idShort']}" if prefix else el["idShort"])
        out.append(p)
        if level == "deep":
            out += paths(children(el), p, level, el.get("modelType") == "SubmodelElementList")
    return out
