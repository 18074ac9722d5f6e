"""TechnicalData: the farm's blueprint (``HouseDesign``) as IDTA Technical Data 1.2, and back.

The blueprint's groups (geometry, equipment.tunnel_fans, ...) are Technical Data
``SubSection`` collections under ``TechnicalProperties``; every field is a Property with
the semantic ID ``urn:flocktwin:sem:1:0:HouseDesign/<path>`` and the field's description
(units in brackets, as in config/design.py); tuples and lists are ordered
SubmodelElementLists. Reading walks the same tree back into a dict that ``HouseDesign``
validates, so export -> onboard gives the same blueprint.
"""

from __future__ import annotations

import datetime as dt
import re
from typing import Any

from basyx.aas import model
from basyx.aas.model import datatypes
from pydantic import BaseModel, ValidationError

from flocktwin.cloud.aas import ids
from flocktwin.cloud.aas.elements import mlp, prop, smc, sml
from flocktwin.config.design import HouseDesign

ROOT = "HouseDesign"
UNIT = re.compile(r"\[([^\]]+)\]\s*$")


class BlueprintError(ValueError):
    """A TechnicalData submodel that does not hold a valid blueprint; the message says where."""


def unit_of(description: str | None) -> str | None:
    """The unit in a field description's trailing brackets (``"... [m]"`` -> ``"m"``)."""
    m = UNIT.search(description or "")
    return m.group(1) if m else None


def _leaf(name: str | None, value: Any, path: str, desc: str | None) -> model.SubmodelElement:
    if isinstance(value, list | tuple):
        items = [_leaf(None, v, f"{path}/item", None) for v in value]
        if items and all(isinstance(i, model.SubmodelElementList) for i in items):
            return sml(name, items, model.SubmodelElementList, sem=ids.sem(path), desc=desc)
        # one value type per list (AASd-109): a list of numbers is a list of doubles
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        vtype = float if numeric else str
        items = [prop(None, float(v) if numeric else str(v), vtype=vtype) for v in value]
        return sml(name, items, model.Property, vtype=vtype, sem=ids.sem(path), desc=desc)
    return prop(name, value, sem=ids.sem(path), desc=desc)


def _section(m: BaseModel, path: str) -> list[model.SubmodelElement]:
    out: list[model.SubmodelElement] = []
    for name, info in type(m).model_fields.items():
        v = getattr(m, name)
        p = f"{path}/{name}"
        if isinstance(v, BaseModel):
            out.append(smc(name, _section(v, p), sem=ids.sem(p), desc=info.description, supp=(ids.TD["SubSection"],)))
        else:
            out.append(_leaf(name, v, p, info.description))
    return out


def leaf_concepts(design: HouseDesign) -> dict[str, tuple[str, str | None]]:
    """Semantic ID -> (field description, unit) of every blueprint field (ConceptDescriptions)."""
    out: dict[str, tuple[str, str | None]] = {}

    def walk(m: BaseModel, path: str) -> None:
        for name, info in type(m).model_fields.items():
            v = getattr(m, name)
            p = f"{path}/{name}"
            if isinstance(v, BaseModel):
                walk(v, p)
            else:
                out[ids.sem(p)] = (info.description or name, unit_of(info.description))

    walk(design, ROOT)
    return out


def technical_data(farm: str, design: HouseDesign, valid: dt.date) -> model.Submodel:
    """The TechnicalData submodel of ``design`` (``valid``: the date the blueprint was read)."""
    general = smc(
        "GeneralInformation",
        [
            mlp("ManufacturerName", "unknown (the blueprint names no builder)", ids.TD["ManufacturerName"]),
            mlp(
                "ManufacturerProductDesignation",
                f"Broiler house {design.name}",
                ids.TD["ManufacturerProductDesignation"],
            ),
            prop("ManufacturerArticleNumber", design.name, ids.TD["ManufacturerArticleNumber"]),
            prop("ManufacturerOrderCode", farm, ids.TD["ManufacturerOrderCode"]),
        ],
        ids.TD["GeneralInformation"],
    )
    further = smc(
        "FurtherInformation",
        [
            mlp(
                "TextStatement",
                "The house's blueprint as the twin and the controllers receive it (flocktwin HouseDesign);"
                " units in each property's description.",
                ids.TD["TextStatement"],
            ),
            prop("ValidDate", valid, ids.TD["ValidDate"]),
        ],
        ids.TD["FurtherInformation"],
    )
    props = smc(
        "TechnicalProperties",
        [smc(ROOT, _section(design, ROOT), sem=ids.sem(ROOT), supp=(ids.TD["SubSection"],))],
        ids.TD["TechnicalProperties"],
    )
    return model.Submodel(
        ids.submodel_id(farm, "TechnicalData"),
        [general, smc("ProductClassifications", [], ids.TD["ProductClassifications"]), props, further],
        id_short="TechnicalData",
        semantic_id=model.ExternalReference((model.Key(model.KeyTypes.GLOBAL_REFERENCE, ids.TECHNICAL_DATA),)),
        administration=model.AdministrativeInformation(version="1", revision="2"),
    )


# ------------------------------------------------------------------ reading back
def _plain(el: model.SubmodelElement, where: str) -> Any:
    if isinstance(el, model.SubmodelElementCollection):
        return {c.id_short: _plain(c, f"{where}.{c.id_short}") for c in el.value}
    if isinstance(el, model.SubmodelElementList):
        return [_plain(c, f"{where}[{i}]") for i, c in enumerate(el.value)]
    if isinstance(el, model.Property):
        v = el.value
        if isinstance(v, datatypes.Date):
            return dt.date(v.year, v.month, v.day)
        return v
    raise BlueprintError(f"{where}: a {type(el).__name__} is not part of a blueprint")


def design_from(sm: model.Submodel) -> HouseDesign:
    """The blueprint held by a TechnicalData submodel (raises BlueprintError naming what is wrong)."""
    try:
        tp = sm.get_referable("TechnicalProperties")
        root = tp.get_referable(ROOT)  # type: ignore[attr-defined]
    except KeyError as exc:
        raise BlueprintError(
            f"submodel {sm.id}: no TechnicalProperties.{ROOT} collection (not a flocktwin TechnicalData)"
        ) from exc
    data = _plain(root, f"TechnicalProperties.{ROOT}")
    try:
        return HouseDesign.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        loc = ".".join(str(p) for p in e["loc"])
        raise BlueprintError(f"TechnicalProperties.{ROOT}.{loc}: {e['msg']}") from exc
