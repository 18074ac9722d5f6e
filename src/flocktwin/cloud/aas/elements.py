"""Small constructors over the BaSyx model: references, properties, collections."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Iterable
from typing import Any

from basyx.aas import model
from basyx.aas.model import datatypes

EN = "en"


def gref(value: str) -> model.ExternalReference:
    """An external reference to a global concept (a semantic ID)."""
    return model.ExternalReference((model.Key(model.KeyTypes.GLOBAL_REFERENCE, value),))


def text(s: str) -> model.MultiLanguageTextType:
    return model.MultiLanguageTextType({EN: s[:1023] or "-"})


def _meta(sem: str | None, desc: str | None, supp: Iterable[str]) -> dict[str, Any]:
    out: dict[str, Any] = {"semantic_id": gref(sem) if sem else None}
    if desc:
        out["description"] = text(desc)
    supp = tuple(supp)
    if supp:
        out["supplemental_semantic_id"] = tuple(gref(s) for s in supp)
    return out


def xsd_type(value: Any) -> type:
    """The BaSyx value type of a Python value (bool before int: bool is an int)."""
    if isinstance(value, bool):
        return bool
    if isinstance(value, int):
        return int
    if isinstance(value, float):
        return float
    if isinstance(value, dt.datetime):
        return dt.datetime
    if isinstance(value, dt.date):
        return datatypes.Date
    return str


def _value(value: Any, vtype: type) -> Any:
    if value is None:
        return None
    if vtype is float:
        v = float(value)
        return v if math.isfinite(v) else None
    if vtype is datatypes.Date and not isinstance(value, datatypes.Date):
        return datatypes.Date(value.year, value.month, value.day)
    return value


def prop(
    id_short: str | None,
    value: Any,
    sem: str | None = None,
    desc: str | None = None,
    vtype: type | None = None,
    supp: Iterable[str] = (),
) -> model.Property:
    """A Property; its value type from ``vtype`` or the value; NaN/None: no value."""
    vtype = vtype or xsd_type(value)
    return model.Property(id_short, vtype, _value(value, vtype), **_meta(sem, desc, supp))


def mlp(id_short: str, value: str, sem: str | None = None, desc: str | None = None) -> model.MultiLanguageProperty:
    return model.MultiLanguageProperty(id_short, text(value), **_meta(sem, desc, ()))


def smc(
    id_short: str | None,
    items: Iterable[model.SubmodelElement],
    sem: str | None = None,
    desc: str | None = None,
    supp: Iterable[str] = (),
) -> model.SubmodelElementCollection:
    return model.SubmodelElementCollection(id_short, [i for i in items if i is not None], **_meta(sem, desc, supp))


def sml(
    id_short: str | None,
    items: list[model.SubmodelElement],
    kind: type,
    vtype: type | None = None,
    sem: str | None = None,
    desc: str | None = None,
    supp: Iterable[str] = (),
) -> model.SubmodelElementList:
    return model.SubmodelElementList(
        id_short, kind, items, value_type_list_element=vtype, order_relevant=True, **_meta(sem, desc, supp)
    )


def file(id_short: str, path: str, content_type: str, sem: str | None = None, desc: str | None = None) -> model.File:
    return model.File(id_short, content_type, path, **_meta(sem, desc, ()))


def utc(t: float | None) -> dt.datetime | None:
    """Epoch seconds -> an aware UTC datetime (None stays None). [s]"""
    if t is None or not math.isfinite(float(t)):
        return None
    return dt.datetime.fromtimestamp(float(t), tz=dt.UTC).replace(microsecond=0)
