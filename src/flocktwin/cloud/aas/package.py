"""Files: AASX packages (ECMA-376 OPC, XML part), AAS JSON and AAS XML; and onboarding, a
farm created from an AASX package whose TechnicalData becomes the farm's blueprint."""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from basyx.aas import model
from basyx.aas.adapter import aasx
from basyx.aas.adapter.json import write_aas_json_file
from basyx.aas.adapter.xml import write_aas_xml_file

from flocktwin.cloud.aas import ids
from flocktwin.cloud.aas.build import FarmAas
from flocktwin.cloud.aas.technical import BlueprintError, design_from
from flocktwin.config.design import HouseDesign

Format = Literal["aasx", "json", "xml"]
FORMATS: tuple[str, ...] = ("aasx", "json", "xml")
XML_NS_31 = b"https://admin-shell.io/aas/3/1"
XML_NS_30 = b"https://admin-shell.io/aas/3/0"


class PackageError(ValueError):
    """A package that cannot be read or onboarded; the message is one line saying why."""


def _merged(aases: list[FarmAas]) -> tuple[model.DictIdentifiableStore, aasx.DictSupplementaryFileContainer]:
    store: model.DictIdentifiableStore = model.DictIdentifiableStore()
    files = aasx.DictSupplementaryFileContainer()
    for a in aases:
        for o in (a.shell, *a.submodels, *a.concepts):
            if o.id not in store:  # concept descriptions are shared between farms
                store.add(o)
        for name, (data, ctype) in a.files.items():
            files.add_file(name, io.BytesIO(data), ctype)
    return store, files


def write(aases: list[FarmAas], out: str | Path | io.BytesIO, fmt: Format = "aasx") -> None:
    """Write the shells (with their submodels, concept descriptions and, in an AASX, files)."""
    store, files = _merged(aases)
    if fmt == "json":
        write_aas_json_file(out, store, indent=1)  # type: ignore[arg-type]
    elif fmt == "xml":
        buf = io.BytesIO()
        write_aas_xml_file(buf, store)
        # BaSyx 2.2 writes the namespace of metamodel 3.1; the elements written are 3.0's
        data = buf.getvalue().replace(XML_NS_31, XML_NS_30)
        if isinstance(out, io.BytesIO):
            out.write(data)
        else:
            Path(out).write_bytes(data)
    elif fmt == "aasx":
        # the package's part is JSON: BaSyx 2.2's XML carries the 3.1 namespace
        with aasx.AASXWriter(out, failsafe=False) as w:  # type: ignore[arg-type]
            w.write_aas([a.shell.id for a in aases], store, files, write_json=True)
    else:
        raise PackageError(f"format {fmt!r}: one of {', '.join(FORMATS)}")


def to_bytes(aases: list[FarmAas], fmt: Format) -> bytes:
    buf = io.BytesIO()
    write(aases, buf, fmt)
    return buf.getvalue()


def read_aasx(path: str | Path) -> tuple[model.DictIdentifiableStore, aasx.DictSupplementaryFileContainer]:
    """Every identifiable and file of an AASX package (PackageError naming what is wrong)."""
    p = Path(path)
    if not p.is_file():
        raise PackageError(f"no file {str(p)!r}")
    if not zipfile.is_zipfile(p):
        raise PackageError(f"{p}: not an AASX package (not a ZIP/OPC file)")
    store: model.DictIdentifiableStore = model.DictIdentifiableStore()
    files = aasx.DictSupplementaryFileContainer()
    try:
        with aasx.AASXReader(p, failsafe=False) as r:
            r.read_into(store, files)
    except Exception as exc:  # basyx raises ValueError, KeyError, TypeError or lxml errors for bad parts
        raise PackageError(
            f"{p}: cannot read the package: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
        ) from exc
    return store, files


@dataclass(frozen=True)
class Onboarded:
    """A farm read from a package: its id, name and blueprint."""

    farm: str
    name: str
    design: HouseDesign
    shell_id: str


def farms_in(store: model.DictIdentifiableStore, source: str = "package") -> list[Onboarded]:
    """The farms of the shells in ``store``: the id from the specific asset id ``farmId`` (else
    the nameplate's serial number), the blueprint from the TechnicalData submodel."""
    shells = [o for o in store if isinstance(o, model.AssetAdministrationShell)]
    if not shells:
        raise PackageError(f"{source}: no Asset Administration Shell in it")
    out = []
    for sh in shells:
        sms: list[model.Submodel] = []
        for ref in sh.submodel:
            try:
                sm = ref.resolve(store)
            except KeyError:
                continue
            sms.append(sm)  # type: ignore[arg-type]
        farm = next((a.value for a in sh.asset_information.specific_asset_id if a.name == "farmId"), None)
        if farm is None:
            for sm in sms:
                if sm.semantic_id is not None and sm.semantic_id.key[0].value == ids.NAMEPLATE:
                    try:
                        farm = str(sm.get_referable("SerialNumber").value)  # type: ignore[attr-defined]
                    except KeyError:
                        pass
        if not farm:
            raise PackageError(
                f"{source}: shell {sh.id}: no farm id (specific asset id 'farmId' or nameplate SerialNumber)"
            )
        tds = [sm for sm in sms if sm.semantic_id is not None and sm.semantic_id.key[0].value == ids.TECHNICAL_DATA]
        if not tds:
            raise PackageError(f"{source}: shell {sh.id}: no TechnicalData submodel ({ids.TECHNICAL_DATA})")
        try:
            design = design_from(tds[0])
        except BlueprintError as exc:
            raise PackageError(f"{source}: shell {sh.id}: {exc}") from exc
        name = farm
        if sh.display_name:
            name = next(iter(sh.display_name.values()))
        out.append(Onboarded(str(farm), name, design, sh.id))
    return out


def onboard(svc: Any, path: str | Path) -> list[Onboarded]:
    """Create (or update) the farms of an AASX package in the cloud service ``svc`` (a
    CloudService): each TechnicalData becomes its farm's blueprint."""
    from flocktwin.cloud.farms import FarmError

    store, _ = read_aasx(path)
    found = farms_in(store, str(path))
    try:
        with svc.tx() as conn:
            for f in found:
                svc.register_farm(f.farm, f.name, f.design, conn=conn)
    except FarmError as exc:
        raise PackageError(f"{path}: {exc}") from exc
    return found


def export_from_store(svc: Any, farms: list[str], out: str | Path, fmt: Format, cloud_url: str) -> int:
    """Write the shells of ``farms`` as the store of ``svc`` (an opened CloudService) holds
    them (live values of the last records); the number written. PackageError for an
    unknown farm."""
    from flocktwin.cloud.aas.build import build
    from flocktwin.cloud.aas.facts import Endpoints, from_service

    found = []
    with svc.engine.connect() as conn:
        for farm in farms:
            f = from_service(svc, conn, farm, Endpoints(cloud_url=cloud_url))
            if f is None:
                raise PackageError(f"no farm {farm!r} in the store {svc.settings.store!r}")
            found.append(build(f))
    write(found, out, fmt)
    return len(found)


def export_from_design(farms: list[str], design: HouseDesign, out: str | Path, fmt: Format, cloud_url: str) -> int:
    """Write a shell per farm id from a blueprint alone (no records: no live values)."""
    from flocktwin.cloud.aas.build import build
    from flocktwin.cloud.aas.facts import Endpoints, from_design
    from flocktwin.cloud.farms import FarmError, check_farm_id

    try:
        for farm in farms:
            check_farm_id(farm)
    except FarmError as exc:
        raise PackageError(str(exc)) from exc
    write([build(from_design(f, design, endpoints=Endpoints(cloud_url=cloud_url))) for f in farms], out, fmt)
    return len(farms)
