"""Identifiers and semantic IDs of the farm's Asset Administration Shell.

IDTA semantic IDs are used where a submodel template defines the element (Digital
Nameplate 2.0, Handover Documentation 1.2, Technical Data 1.2, Time Series Data 1.1,
Asset Interfaces Description 1.0 with the W3C WoT vocabularies). Everything else gets
an IRI of our own scheme (docs/aas.md):

- shells ``urn:flocktwin:aas:<farm>``, assets ``urn:flocktwin:asset:<farm>``, submodels
  ``urn:flocktwin:aas:<farm>:sm:<Name>``;
- semantic IDs ``urn:flocktwin:sem:1:0:<Path>``, where ``<Path>`` names the concept (e.g.
  ``HouseDesign/geometry/length_m``, ``HealthAndWelfare/FeltTemperature``,
  ``signal/temp_1``); ``1:0`` is the version of this scheme.
"""

from __future__ import annotations

import re

SCHEME = "urn:flocktwin"
SEM = f"{SCHEME}:sem:1:0:"


def shell_id(farm: str) -> str:
    return f"{SCHEME}:aas:{farm}"


def asset_id(farm: str) -> str:
    return f"{SCHEME}:asset:{farm}"


def submodel_id(farm: str, name: str) -> str:
    return f"{SCHEME}:aas:{farm}:sm:{name}"


def sem(path: str) -> str:
    """Our semantic ID of the concept ``path``."""
    return SEM + path


def id_short(text: str, prefix: str = "") -> str:
    """A valid idShort (a letter first; letters, digits, '_'; not ending in '-') from ``text``."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", text)
    if prefix or not s[:1].isalpha():
        s = (prefix or "X_") + s
    return s[:128]


# ------------------------------------------------------------------ IDTA submodel templates
NAMEPLATE = "https://admin-shell.io/zvei/nameplate/2/0/Nameplate"
CONTACT_INFORMATION = "https://admin-shell.io/zvei/nameplate/1/0/ContactInformations/ContactInformation"
NP = {  # Digital Nameplate 2.0 (IDTA 02006-2-0), ECLASS IRDIs
    "URIOfTheProduct": "0173-1#02-AAY811#001",
    "ManufacturerName": "0173-1#02-AAO677#002",
    "ManufacturerProductDesignation": "0173-1#02-AAW338#001",
    "ManufacturerProductRoot": "0173-1#02-AAU732#001",
    "ManufacturerProductFamily": "0173-1#02-AAU731#001",
    "ManufacturerProductType": "0173-1#02-AAO057#002",
    "SerialNumber": "0173-1#02-AAM556#002",
    "YearOfConstruction": "0173-1#02-AAP906#001",
    "DateOfManufacture": "0173-1#02-AAR972#002",
    "SoftwareVersion": "0173-1#02-AAM737#002",
    "CompanyLogo": "0173-1#02-AAQ163#002",
    # ContactInformation (Contact Information 1.0)
    "RoleOfContactPerson": "0173-1#02-AAO204#003",
    "Company": "0173-1#02-AAW001#001",
    "CityTown": "0173-1#02-AAO132#002",
    "NationalCode": "0173-1#02-AAO134#002",
    "AddressOfAdditionalLink": "0173-1#02-AAQ326#002",
}
ROLE_TECHNICAL = "0173-1#07-AAS931#001"

HANDOVER = "0173-1#01-AHF578#001"
HD = {  # Handover Documentation 1.2 (IDTA 02004-1-2)
    "Document": "0173-1#02-ABI500#001/0173-1#01-AHF579#001",
    "DocumentId": "0173-1#02-ABI501#001/0173-1#01-AHF580#001",
    "DocumentDomainId": "0173-1#02-ABH994#001",
    "ValueId": "0173-1#02-AAO099#002",
    "IsPrimary": "0173-1#02-ABH995#001",
    "DocumentClassification": "0173-1#02-ABI502#001/0173-1#01-AHF581#001",
    "ClassId": "0173-1#02-ABH996#001",
    "ClassName": "0173-1#02-AAO102#003",
    "ClassificationSystem": "0173-1#02-ABH997#001",
    "DocumentVersion": "0173-1#02-ABI503#001/0173-1#01-AHF582#001",
    "Language": "0173-1#02-AAN468#006",
    "DocumentVersionId": "0173-1#02-AAO100#002",
    "Title": "0173-1#02-AAO105#002",
    "Summary": "0173-1#02-AAO106#002",
    "StatusSetDate": "0173-1#02-ABI000#001",
    "StatusValue": "0173-1#02-ABI001#001",
    "OrganizationName": "0173-1#02-ABI002#001",
    "OrganizationOfficialName": "0173-1#02-ABI004#001",
    "DigitalFile": "0173-1#02-ABI504#001/0173-1#01-AHF583#001",
}

TECHNICAL_DATA = "https://admin-shell.io/ZVEI/TechnicalData/Submodel/1/2"
TD = {  # Technical Data 1.2 (IDTA 02003-1-2)
    "GeneralInformation": "https://admin-shell.io/ZVEI/TechnicalData/GeneralInformation/1/1",
    "ProductClassifications": "https://admin-shell.io/ZVEI/TechnicalData/ProductClassifications/1/1",
    "TechnicalProperties": "https://admin-shell.io/ZVEI/TechnicalData/TechnicalProperties/1/1",
    "FurtherInformation": "https://admin-shell.io/ZVEI/TechnicalData/FurtherInformation/1/1",
    "SubSection": "https://admin-shell.io/ZVEI/TechnicalData/SubSection/1/1",
    "TextStatement": "https://admin-shell.io/ZVEI/TechnicalData/TextStatement/1/1",
    "ValidDate": "https://admin-shell.io/ZVEI/TechnicalData/ValidDate/1/1",
    "ManufacturerName": "0173-1#02-AAO677#002",
    "ManufacturerProductDesignation": "0173-1#02-AAW338#001",
    "ManufacturerArticleNumber": "0173-1#02-AAO676#003",
    "ManufacturerOrderCode": "0173-1#02-AAO227#002",
}

TIME_SERIES = "https://admin-shell.io/idta/TimeSeries/1/1"
_TS = "https://admin-shell.io/idta/TimeSeries/"
TS = {  # Time Series Data 1.1 (IDTA 02008-1-1)
    "Metadata": _TS + "Metadata/1/1",
    "MetadataName": _TS + "Metadata/Name/1/1",
    "MetadataDescription": _TS + "Metadata/Description/1/1",
    "Record": _TS + "Record/1/1",
    "Records": _TS + "Records/1/1",
    "Time": _TS + "UtcTime/1/1",
    "Segments": _TS + "Segments/1/1",
    "InternalSegment": _TS + "Segments/InternalSegment/1/1",
    "LinkedSegment": _TS + "Segments/LinkedSegment/1/1",
    "Name": _TS + "Segment/Name/1/1",
    "Description": _TS + "Segment/Description/1/1",
    "RecordCount": _TS + "Segment/RecordCount/1/1",
    "StartTime": _TS + "Segment/StartTime/1/1",
    "EndTime": _TS + "Segment/EndTime/1/1",
    "SamplingInterval": _TS + "Segment/SamplingInterval/1/1",
    "State": _TS + "Segment/State/1/1",
    "LastUpdate": _TS + "Segment/LastUpdate/1/1",
    "Endpoint": _TS + "Endpoint/1/1",
    "Query": _TS + "Query/1/1",
}

_AID = "https://admin-shell.io/idta/AssetInterfacesDescription/1/0/"
_TD = "https://www.w3.org/2019/wot/td#"
_HCTL = "https://www.w3.org/2019/wot/hypermedia#"
AID = {  # Asset Interfaces Description 1.0 (IDTA 02017-1-0) and the W3C WoT vocabularies
    "Submodel": _AID + "Submodel",
    "Interface": _AID + "Interface",
    "EndpointMetadata": _AID + "EndpointMetadata",
    "InteractionMetadata": _AID + "InteractionMetadata",
    "PropertyDefinition": _AID + "PropertyDefinition",
    "key": _AID + "key",
    "title": _TD + "title",
    "base": _TD + "baseURI",
    "contentType": _HCTL + "forContentType",
    "security": _TD + "hasSecurityConfiguration",
    "properties": _TD + "PropertyAffordance",
    "forms": _TD + "hasForm",
    "href": _HCTL + "hasTarget",
    "type": "https://www.w3.org/1999/02/22-rdf-syntax-ns#type",
    "unit": "https://schema.org/unitCode",
    "modbus_function": "https://www.w3.org/2019/wot/modbus#hasFunction",
    "modbus_type": "https://www.w3.org/2019/wot/modbus#hasPayloadDataType",
    "modbus_mostSignificantWord": "https://www.w3.org/2019/wot/modbus#hasMostSignificantWord",
    "modbus_zeroBasedAddressing": "https://www.w3.org/2019/wot/modbus#hasZeroBasedAddressingFlag",
    "mqv_controlPacket": "https://www.w3.org/2019/wot/mqtt#hasControlPacket",
    "mqv_qos": "https://www.w3.org/2019/wot/mqtt#hasQoSFlag",
    # the protocols, as the interfaces' supplemental semantic IDs
    "modbus": "http://www.w3.org/2011/modbus",
    "mqtt": "http://www.w3.org/2011/mqtt",
    "td": "https://www.w3.org/2019/wot/td",
}
