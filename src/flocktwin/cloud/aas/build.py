"""One Asset Administration Shell per farm, from :class:`~flocktwin.cloud.aas.facts.FarmFacts`.

The six submodels (docs/aas.md): Identification (IDTA Digital Nameplate 2.0),
Documentation (IDTA Handover Documentation 1.2), TechnicalData (the blueprint, IDTA
Technical Data 1.2), DynamicOperationalData (IDTA Time Series Data 1.1: the live values
and links to the cloud's history endpoints), HealthAndWelfare and
DigitalTwinConfiguration (with an IDTA Asset Interfaces Description of the Modbus, OPC UA
and MQTT endpoints; :mod:`~flocktwin.cloud.aas.interfaces`).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

from basyx.aas import model

from flocktwin.cloud.aas import ids
from flocktwin.cloud.aas.elements import file, gref, mlp, prop, smc, sml, text, utc
from flocktwin.cloud.aas.facts import TWIN_PARAMETERS, FarmFacts, welfare_figures
from flocktwin.cloud.aas.interfaces import asset_interfaces
from flocktwin.cloud.aas.technical import leaf_concepts, technical_data, unit_of

SUBMODELS = (
    "Identification",
    "Documentation",
    "TechnicalData",
    "DynamicOperationalData",
    "HealthAndWelfare",
    "DigitalTwinConfiguration",
)
FILES = "/aasx/files/"
LOGO = FILES + "flocktwin-logo.svg"
LOGO_SVG = (
    b'<svg xmlns="http://www.w3.org/2000/svg" width="120" height="40" viewBox="0 0 120 40">'
    b'<rect width="120" height="40" rx="6" fill="#2f5d50"/>'
    b'<text x="60" y="26" font-family="sans-serif" font-size="16" fill="#fff" text-anchor="middle">flocktwin</text>'
    b"</svg>"
)


@dataclass
class FarmAas:
    """A farm's shell, its submodels, the concept descriptions of our own semantic IDs and
    the supplementary files (package path -> (bytes, content type))."""

    shell: model.AssetAdministrationShell
    submodels: list[model.Submodel]
    concepts: list[model.ConceptDescription] = field(default_factory=list)
    files: dict[str, tuple[bytes, str]] = field(default_factory=dict)

    def store(self) -> model.DictIdentifiableStore:
        st: model.DictIdentifiableStore = model.DictIdentifiableStore()
        for o in (self.shell, *self.submodels, *self.concepts):
            st.add(o)
        return st


def _submodel(
    f: FarmFacts, name: str, elements: list, sem: str, version: tuple[str, str] | None = None
) -> model.Submodel:
    return model.Submodel(
        ids.submodel_id(f.farm, name),
        [e for e in elements if e is not None],
        id_short=name,
        semantic_id=gref(sem),
        administration=None
        if version is None
        else model.AdministrativeInformation(version=version[0], revision=version[1]),
    )


def identification(f: FarmFacts) -> model.Submodel:
    """IDTA Digital Nameplate 2.0. The asset is the farm's house as its twin knows it: the
    blueprint names no builder, so the nameplate is the twin installation's (flocktwin), its
    serial number the farm id and its year of construction the year the farm was registered."""
    contact = smc(
        "ContactInformation",
        [
            prop("RoleOfContactPerson", ids.ROLE_TECHNICAL, ids.NP["RoleOfContactPerson"]),
            mlp("Company", "flocktwin project", ids.NP["Company"]),
            mlp("NationalCode", "-", ids.NP["NationalCode"]),
            mlp("CityTown", "-", ids.NP["CityTown"]),
            prop("AddressOfAdditionalLink", f.endpoints.cloud_url, ids.NP["AddressOfAdditionalLink"]),
        ],
        ids.CONTACT_INFORMATION,
    )
    return _submodel(
        f,
        "Identification",
        [
            prop("URIOfTheProduct", ids.asset_id(f.farm), ids.NP["URIOfTheProduct"]),
            mlp("ManufacturerName", "flocktwin", ids.NP["ManufacturerName"]),
            mlp(
                "ManufacturerProductDesignation",
                f"Broiler house digital twin: {f.design.name}",
                ids.NP["ManufacturerProductDesignation"],
            ),
            contact,
            mlp("ManufacturerProductRoot", "Broiler house", ids.NP["ManufacturerProductRoot"]),
            mlp("ManufacturerProductFamily", "flocktwin broiler house twin", ids.NP["ManufacturerProductFamily"]),
            mlp("ManufacturerProductType", f.design.name, ids.NP["ManufacturerProductType"]),
            prop("SerialNumber", f.farm, ids.NP["SerialNumber"]),
            prop("YearOfConstruction", str(f.registered.year), ids.NP["YearOfConstruction"]),
            prop("DateOfManufacture", f.registered, ids.NP["DateOfManufacture"]),
            mlp("SoftwareVersion", f.software, ids.NP["SoftwareVersion"]),
            file("CompanyLogo", LOGO, "image/svg+xml", ids.NP["CompanyLogo"]),
        ],
        ids.NAMEPLATE,
        ("2", "0"),
    )


def blueprint_path(farm: str) -> str:
    return f"{FILES}{ids.id_short(farm, 'farm_')}-blueprint.json"


def documentation(f: FarmFacts) -> model.Submodel:
    """IDTA Handover Documentation 1.2: one document, the blueprint as JSON (its DigitalFile)."""
    hd = ids.HD
    doc = smc(
        "Document01",
        [
            smc(
                "DocumentId",
                [
                    prop("DocumentDomainId", "flocktwin", hd["DocumentDomainId"]),
                    prop("ValueId", f"{f.farm}/blueprint", hd["ValueId"]),
                    prop("IsPrimary", True, hd["IsPrimary"]),
                ],
                hd["DocumentId"],
            ),
            smc(
                "DocumentClassification",
                [
                    prop("ClassId", "02-01", hd["ClassId"]),
                    mlp("ClassName", "Technical specification", hd["ClassName"]),
                    prop("ClassificationSystem", "VDI2770:2018", hd["ClassificationSystem"]),
                ],
                hd["DocumentClassification"],
            ),
            smc(
                "DocumentVersion",
                [
                    prop("Language", "en", hd["Language"]),
                    prop("DocumentVersionId", "1", hd["DocumentVersionId"]),
                    mlp("Title", f"Blueprint of {f.design.name} ({f.farm})", hd["Title"]),
                    mlp(
                        "Summary",
                        "The house design the twin and the controllers receive (flocktwin HouseDesign, JSON).",
                        hd["Summary"],
                    ),
                    prop("StatusSetDate", f.registered, hd["StatusSetDate"]),
                    prop("StatusValue", "Released", hd["StatusValue"]),
                    prop("OrganizationName", "flocktwin", hd["OrganizationName"]),
                    prop("OrganizationOfficialName", "flocktwin project", hd["OrganizationOfficialName"]),
                    file("DigitalFile", blueprint_path(f.farm), "application/json", hd["DigitalFile"]),
                ],
                hd["DocumentVersion"],
            ),
        ],
        hd["Document"],
    )
    return _submodel(f, "Documentation", [doc], ids.HANDOVER, ("1", "2"))


def _ts_segment_props(name: str, desc: str, start: float | None, end: float | None, state: str) -> list:
    ts = ids.TS
    return [
        mlp("Name", name, ts["Name"]),
        mlp("Description", desc, ts["Description"]),
        prop("StartTime", utc(start), ts["StartTime"], vtype=dt.datetime),
        prop("EndTime", utc(end), ts["EndTime"], vtype=dt.datetime),
        prop("State", state, ts["State"]),
        prop("LastUpdate", utc(end), ts["LastUpdate"], vtype=dt.datetime),
    ]


def dynamic_operational_data(f: FarmFacts) -> model.Submodel:
    """IDTA Time Series Data 1.1: the record layout, the latest values (an internal segment)
    and the cloud's history, hourly statistics and twin estimate (linked segments)."""
    ts = ids.TS
    names = sorted(set(f.signals) | set(f.live))
    record = smc(
        "Record",
        [prop("Time", None, ts["Time"], vtype=dt.datetime)]
        + [
            prop(ids.id_short(n), None, ids.sem(f"signal/{n}"), f"{n} [{f.units.get(n) or '-'}]", vtype=float)
            for n in names
        ],
        ts["Record"],
    )
    meta = smc(
        "Metadata",
        [
            mlp("Name", f"Climate of {f.name}", ts["MetadataName"]),
            mlp(
                "Description",
                "Sensors and actuator positions of the house as the edge reports them.",
                ts["MetadataDescription"],
            ),
            record,
        ],
        ts["Metadata"],
    )
    live = smc(
        "Record1",
        [prop("Time", utc(f.live_t), ts["Time"], vtype=dt.datetime)]
        + [prop(ids.id_short(n), f.live.get(n), ids.sem(f"signal/{n}"), vtype=float) for n in names if n in f.live],
        ts["Record"],
    )
    internal = smc(
        "LiveValues",
        [
            *_ts_segment_props(
                "Live values",
                "The latest snapshot of every signal (cloud store, live).",
                f.live_t,
                f.live_t,
                "in progress",
            ),
            prop("RecordCount", 1 if f.live else 0, ts["RecordCount"]),
            smc("Records", [live] if f.live else [], ts["Records"]),
        ],
        ts["InternalSegment"],
    )
    api = f"{f.endpoints.cloud_url}/api/v1/farms/{f.farm}"

    def linked(
        id_short: str, name: str, desc: str, path: str, query: str, interval: str | None
    ) -> model.SubmodelElement:
        return smc(
            id_short,
            [
                *_ts_segment_props(name, desc, f.history_first_t, f.history_last_t, "in progress"),
                prop("SamplingInterval", interval, ts["SamplingInterval"]) if interval else None,
                prop("Endpoint", f"{api}/{path}", ts["Endpoint"]),
                prop("Query", query, ts["Query"]),
            ],
            ts["LinkedSegment"],
        )

    segments = smc(
        "Segments",
        [
            internal,
            linked(
                "History",
                "History (swinging door)",
                "Archived points within the door's error bound; GET with a bearer token (docs/cloud.md).",
                "history",
                "resolution_s=0&hours=24",
                None,
            ),
            linked(
                "Resampled",
                "History resampled",
                "Linear interpolation of the archived points.",
                "history",
                "resolution_s=300&hours=24",
                "PT5M",
            ),
            linked(
                "HourlyStatistics",
                "Hourly statistics",
                "Exact hourly aggregates of the 1-Hz samples.",
                "history",
                "resolution_s=3600&hours=168",
                "PT1H",
            ),
            linked(
                "TwinEstimate",
                "Twin estimate",
                "The twin's estimate at each hourly snapshot, with its band.",
                "twin",
                "hours=24",
                "PT1H",
            ),
        ],
        ts["Segments"],
    )
    return _submodel(f, "DynamicOperationalData", [meta, segments], ids.TIME_SERIES, ("1", "1"))


def health_and_welfare(f: FarmFacts) -> model.Submodel:
    """The flock's welfare now: THI, felt temperature, the TNZ band and status, gas and RH
    means, the status the dashboard shows and the twin's bird mass beside the Ross reference."""
    from flocktwin.standards import expected_weight

    w = welfare_figures(f)
    s = "HealthAndWelfare/"

    def p(name: str, v: object, unit: str, what: str, vtype: type = float) -> model.Property:
        return prop(name, v, ids.sem(s + name), f"{what} [{unit}]", vtype=vtype)

    band = w["band_c"]
    elements = [
        prop("ValidAt", utc(f.live_t), ids.sem(s + "ValidAt"), "Time of the live values used", vtype=dt.datetime),
        p("AgeDays", f.age_days, "d", "Flock age"),
        p("AirTemperature", w["t_air_c"], "°C", "Mean house air temperature"),
        p("FeltTemperature", w["felt_c"], "°C", "Mean air temperature less the wind chill of the last hour"),
        p("THI", w["thi"], "°C", "Broiler temperature-humidity index 0.85 t_db + 0.15 t_wb (Tao & Xin 2003)"),
        p("RelativeHumidity", w["rh_pct"], "%", "Mean house RH"),
        p("NH3", w["nh3_ppm"], "ppm", "Mean ammonia"),
        p("CO2", w["co2_ppm"], "ppm", "Mean carbon dioxide"),
        p("TargetTemperature", w["target_c"], "°C", "Ross target for the age"),
        None
        if band is None
        else model.Range(
            "TnzBand",
            float,
            band[0],
            band[1],
            semantic_id=gref(ids.sem(s + "TnzBand")),
            description=text("Welfare band for the age [°C]"),
        ),
        prop("TnzStatus", w["tnz_status"], ids.sem(s + "TnzStatus"), "below, within or above the band, or unknown"),
        prop("WelfareStatus", f.welfare_status, ids.sem(s + "WelfareStatus"), "ok, warn, alarm or unknown"),
        None
        if not f.welfare_reasons
        else sml(
            "WelfareReasons",
            [prop(None, r, vtype=str) for r in f.welfare_reasons],
            model.Property,
            vtype=str,
            sem=ids.sem(s + "WelfareReasons"),
        ),
        p("OpenAlerts", f.open_alerts, "-", "Open alerts", vtype=int),
        smc(
            "PredictedOutcomes",
            [
                p(
                    "EstimatedBirdMass",
                    f.twin_state.get("bird_mass_kg"),
                    "kg",
                    "The twin's estimate of the mean bird mass",
                ),
                p(
                    "ReferenceBodyWeight",
                    None if f.age_days is None else float(expected_weight(f.age_days)),
                    "kg",
                    "Ross 308 reference weight for the age",
                ),
            ],
            ids.sem(s + "PredictedOutcomes"),
        ),
    ]
    return _submodel(f, "HealthAndWelfare", elements, ids.sem("HealthAndWelfare"), ("1", "0"))


def twin_configuration(f: FarmFacts, with_interfaces: bool = True) -> model.Submodel:
    """Model versions, the twin's calibrated parameters (θ) from its latest snapshot, the last
    update and the Asset Interfaces Description of the farm's endpoints."""
    s = "DigitalTwinConfiguration/"
    theta = [
        prop(k, f.twin_state.get(k), ids.sem(s + f"Theta/{k}"), vtype=float)
        for k in TWIN_PARAMETERS
        if k in f.twin_state
    ]
    elements = [
        prop("SoftwareVersion", f.software, ids.sem(s + "SoftwareVersion")),
        prop("TwinModel", "flocktwin.twin grey-box house model with an EKF (11 states)", ids.sem(s + "TwinModel")),
        prop("BlueprintName", f.design.name, ids.sem(s + "BlueprintName")),
        prop(
            "LastUpdate", utc(f.last_record_t), ids.sem(s + "LastUpdate"), "The newest record's time", vtype=dt.datetime
        ),
        prop("LastContact", utc(f.last_contact), ids.sem(s + "LastContact"), "Cloud clock", vtype=dt.datetime),
        prop("Link", f.link, ids.sem(s + "Link"), "up, down or never"),
        None
        if not theta
        else smc(
            "Theta",
            [prop("ValidAt", utc(f.twin_t), ids.sem(s + "Theta/ValidAt"), vtype=dt.datetime), *theta],
            ids.sem(s + "Theta"),
        ),
        asset_interfaces(f) if with_interfaces else None,
    ]
    return _submodel(f, "DigitalTwinConfiguration", elements, ids.sem("DigitalTwinConfiguration"), ("1", "0"))


def concepts(f: FarmFacts) -> list[model.ConceptDescription]:
    """ConceptDescriptions (IEC 61360) of the blueprint's semantic IDs, with their units."""
    out = []
    ref = model.ExternalReference(
        (
            model.Key(
                model.KeyTypes.GLOBAL_REFERENCE,
                "https://admin-shell.io/DataSpecificationTemplates/DataSpecificationIec61360/3",
            ),
        )
    )
    for sid, (desc, unit) in leaf_concepts(f.design).items():
        name = sid.rsplit("/", 1)[-1]
        content = model.DataSpecificationIEC61360(
            model.PreferredNameTypeIEC61360({"en": name[:255]}),
            definition=model.DefinitionTypeIEC61360({"en": desc[:1023]}),
            unit=unit or unit_of(desc),
        )
        out.append(
            model.ConceptDescription(
                sid,
                id_short=ids.id_short(name),
                embedded_data_specifications=(model.EmbeddedDataSpecification(ref, content),),
            )
        )
    return out


DYNAMIC = ("DynamicOperationalData", "HealthAndWelfare", "DigitalTwinConfiguration")


def dynamic_submodels(f: FarmFacts) -> list[model.Submodel]:
    """The submodels whose values change with the records (DigitalTwinConfiguration without
    its Asset Interfaces Description, which depends on the endpoints only)."""
    return [dynamic_operational_data(f), health_and_welfare(f), twin_configuration(f, with_interfaces=False)]


def build(f: FarmFacts, with_concepts: bool = True) -> FarmAas:
    """The farm's shell with its six submodels (and the files they point to)."""
    import json

    sms = [
        identification(f),
        documentation(f),
        technical_data(f.farm, f.design, f.registered),
        dynamic_operational_data(f),
        health_and_welfare(f),
        twin_configuration(f),
    ]
    shell = model.AssetAdministrationShell(
        model.AssetInformation(
            model.AssetKind.INSTANCE,
            global_asset_id=ids.asset_id(f.farm),
            specific_asset_id=(model.SpecificAssetId("farmId", f.farm),),
            asset_type="urn:flocktwin:assettype:broiler-house",
        ),
        ids.shell_id(f.farm),
        id_short=ids.id_short(f.farm, "Farm_"),
        display_name=model.MultiLanguageNameType({"en": f.name[:128]}),
        description=text(f"{f.name}: the broiler house {f.design.name} and its digital twin"),
        administration=model.AdministrativeInformation(version="1", revision="0"),
        submodel={model.ModelReference.from_referable(sm) for sm in sms},
    )
    files = {
        LOGO: (LOGO_SVG, "image/svg+xml"),
        blueprint_path(f.farm): (json.dumps(f.design.model_dump(mode="json"), indent=1).encode(), "application/json"),
    }
    return FarmAas(shell, sms, concepts(f) if with_concepts else [], files)
