"""The IDTA Asset Interfaces Description (1.0) of a farm's three endpoints, as a collection
of DigitalTwinConfiguration: the barn controller's Modbus TCP map (every point of
``field/maps/barn.toml``), the edge's OPC UA server (``edge/opcua.py``'s address space)
and the MQTT topics (the record stream and Sparkplug B). AID 1.0 has no OPC UA binding:
that interface uses the AID structure with ``urn:flocktwin:sem:1:0:opcua/...`` terms."""

from __future__ import annotations

from typing import Any

from basyx.aas import model

from flocktwin.cloud.aas import ids
from flocktwin.cloud.aas.elements import prop, smc

AID = ids.AID
MODBUS_FUNCTION = {
    "coil": "readCoil",
    "discrete": "readDiscreteInput",
    "input": "readInputRegister",
    "holding": "readHoldingRegister",
}
MODBUS_TYPE = {
    "bool": "xsd:boolean",
    "int16": "xsd:short",
    "uint16": "xsd:unsignedShort",
    "int32": "xsd:int",
    "uint32": "xsd:unsignedInt",
    "float32": "xsd:float",
}


def _interface(id_short: str, title: str, base: str, content_type: str, protocol: str, props: list) -> Any:
    return smc(
        id_short,
        [
            prop("title", title, AID["title"]),
            smc(
                "EndpointMetadata",
                [prop("base", base, AID["base"]), prop("contentType", content_type, AID["contentType"])],
                AID["EndpointMetadata"],
            ),
            smc("InteractionMetadata", [smc("properties", props, AID["properties"])], AID["InteractionMetadata"]),
        ],
        AID["Interface"],
        supp=(AID["td"], protocol),
    )


def _property(name: str, title: str, unit: str | None, forms: list) -> Any:
    return smc(
        ids.id_short(name),
        [
            prop("key", name, AID["key"]),
            prop("title", title, AID["title"]),
            prop("unit", unit, AID["unit"]) if unit and unit != "-" else None,
            smc("forms", forms, AID["forms"]),
        ],
        AID["PropertyDefinition"],
    )


def modbus(base: str) -> Any:
    from flocktwin.field.registers import load_map

    rmap = load_map()
    props = []
    for p in rmap.points:
        forms = [
            prop("href", f"/{rmap.unit_id}/{p.address}?quantity={p.width}", AID["href"]),
            prop("modbus_function", MODBUS_FUNCTION[p.table], AID["modbus_function"]),
            prop("modbus_type", MODBUS_TYPE[p.type], AID["modbus_type"]),
            prop("modbus_zeroBasedAddressing", True, AID["modbus_zeroBasedAddressing"]),
        ]
        if p.word_order is not None:
            forms.append(prop("modbus_mostSignificantWord", p.word_order == "big", AID["modbus_mostSignificantWord"]))
        props.append(_property(p.name, f"{p.description} (x{p.scale:g})", p.unit, forms))
    return _interface(
        "InterfaceMODBUS",
        f"Barn controller Modbus TCP map {rmap.name} v{rmap.version}",
        base,
        "application/octet-stream",
        AID["modbus"],
        props,
    )


def opcua(base: str, signals: tuple[str, ...]) -> Any:
    from flocktwin.twin.layout import STATE_NAMES

    op = ids.sem("opcua/")
    ns = "urn:flocktwin:edge"
    nodes = [("FarmId", "House.FarmId", "Farm id")]
    nodes += [(s, f"House.Sensors.{s}", f"Sensor {s}") for s in signals if not s.startswith("pos_")]
    nodes += [(f"twin_{s}", f"House.Twin.{s}", f"Twin estimate {s}") for s in STATE_NAMES]
    props = [
        smc(
            ids.id_short(key),
            [
                prop("key", key, AID["key"]),
                prop("title", title, AID["title"]),
                smc(
                    "forms",
                    [prop("href", f"nsu={ns};s={nid}", AID["href"]), prop("opcua_service", "Read", op + "service")],
                    AID["forms"],
                ),
            ],
            AID["PropertyDefinition"],
        )
        for key, nid, title in nodes
    ]
    return _interface(
        "InterfaceOPCUA",
        "Edge OPC UA server (namespace urn:flocktwin:edge)",
        base,
        "application/opcua",
        op + "binding",
        props,
    )


def mqtt(base: str, farm: str, group: str) -> Any:
    topics = [
        ("records_up", f"flocktwin/{farm}/up", "publish", 1, "The edge's record stream (CBOR envelopes)"),
        ("records_ack", f"flocktwin/{farm}/ack", "subscribe", 1, "The cloud's stored watermark per stream"),
        ("commands_down", f"flocktwin/{farm}/down", "subscribe", 1, "Setpoint plans, hard sync, parameter updates"),
        ("sparkplug_ndata", f"spBv1.0/{group}/NDATA/{farm}", "publish", 0, "Sparkplug B 3.0 live metrics"),
        ("sparkplug_ncmd", f"spBv1.0/{group}/NCMD/{farm}", "subscribe", 0, "Sparkplug B node commands (Rebirth)"),
    ]
    props = [
        _property(
            key,
            title,
            None,
            [
                prop("href", topic, AID["href"]),
                prop("mqv_controlPacket", packet, AID["mqv_controlPacket"]),
                prop("mqv_qos", str(qos), AID["mqv_qos"]),
            ],
        )
        for key, topic, packet, qos, title in topics
    ]
    return _interface("InterfaceMQTT", "Farm MQTT topics", base, "application/cbor", AID["mqtt"], props)


def asset_interfaces(f: Any) -> model.SubmodelElementCollection:
    """The AID collection of a farm (``f``: FarmFacts)."""
    e = f.endpoints
    signals = f.signals or ("temp_1", "rh_1", "co2_1", "nh3_1", "t_out")
    return smc(
        "AssetInterfacesDescription",
        [modbus(e.modbus), opcua(e.opcua, signals), mqtt(e.mqtt, f.farm, e.sparkplug_group)],
        ids.sem("DigitalTwinConfiguration/AssetInterfacesDescription"),
        supp=(AID["Submodel"],),
    )
