"""Component metadata as PX4 serves it: the general and parameter metadata files, made from the parameter
declarations, and the COMPONENT_METADATA message that points to them.

Inputs: the ``ParamDef`` declarations (``ParamStore.definitions()``: name, kind, unit, range, default,
description, group), the component id and the flight software version. Outputs: ``ComponentMetadata`` (the
files by FTP path, their CRCs and ``mftp://`` URIs) and ``component_metadata_message``. Pure: made once when the
endpoint starts, from the declarations, never from a checked-in copy; the FTP server (``ftp``) serves the files.

The conversation (MAVLink component information protocol, https://mavlink.io/en/services/component_information.html,
as PX4 answers it and QGroundControl asks): MAV_CMD_REQUEST_MESSAGE 397 -> ACCEPTED, then COMPONENT_METADATA
(time_boot_ms, file_crc of the general file, uri of the general file); the ground station downloads the general
file over MAVLink FTP, reads its ``metadataTypes`` (here one: COMP_METADATA_TYPE_PARAMETER with the parameter
file's uri and fileCrc), downloads that file and takes each parameter's description, unit, range and default
from it. QGroundControl caches each file under its CRC, so a changed declaration (a new CRC) is downloaded again.

Formats:

- General file (mavlink component_metadata/general.schema.json): ``{"version": 1, "firmwareVersion": "0.1.0",
  "metadataTypes": [{"type": 1, "uri": ..., "fileCrc": ...}]}``.
- Parameter file (parameter.schema.json, the keys QGroundControl's ``FactMetaData::createFromJsonObject``
  reads; PX4's ``px4params/jsonout.py`` writes the same): ``{"version": 1, "parameters": [{"name", "type",
  "shortDesc", "units", "default", "min", "max", "decimalPlaces", "increment" (int parameters), "group",
  "category": "Standard", "values" (bool parameters: 0 Disabled, 1 Enabled, as PX4 writes its booleans)}]}``.
  ``type`` is the MAVLink type the parameter travels as: "Float" for every one, int parameters included, since
  every PARAM_VALUE is REAL32 (``param_protocol.WIRE_PARAM_TYPE``, docs/gcs.md section 6); an int parameter is
  told by decimalPlaces 0 and increment 1. ``units`` is the declared unit except the pseudo-units "bool" and
  "enum" (no unit: the values, or the description, say what the numbers mean). ``version`` is 1 in both files:
  QGroundControl (every version read, CompInfoGeneral/CompInfoParam) takes version 1 only, which is what PX4
  writes, although the newest parameter.schema.json says a minimum of 2.
- Served as plain JSON, not ``.json.xz``: QGroundControl decompresses only a name ending in ``.xz`` and takes
  plain JSON as it is; the files are small (the parameter file is about 13 kB for the 56 parameters: 54 FTP packets),
  and any FTP client can read them. PX4 compresses because its files sit in flash and cross radio links.
- CRC: MAVLink's CRC32 (``ftp.mavlink_crc32``: starting at 0, no final XOR), over the bytes served, as PX4's
  generator computes ``component_general_crc`` and each ``fileCrc``.
- URI: ``mftp://[;comp=1]/component_information/general.json`` (the FTP URL scheme of mavlink.io/en/services/ftp.html
  with the component named). QGroundControl's FTPManager turns it into component 1 and the path
  ``//component_information/general.json``, MAVSDK into ``/component_information/general.json``; the FTP server
  reads both. PX4 sends the form without the component, ``mftp://etc/extras/component_general.json.xz``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.dialect import component_metadata as dialect
from autopilot.gcs.ftp import mavlink_crc32
from autopilot.gcs.param_protocol import WIRE_PARAM_TYPE
from autopilot.params import ParamDef

COMP_METADATA_TYPE_GENERAL = 0
COMP_METADATA_TYPE_PARAMETER = 1
"""Values of upstream's COMP_METADATA_TYPE enum (not in pymavlink 2.4.50; PX4 component_information/CMakeLists.txt
and QGroundControl use the same numbers)."""
METADATA_DIR = "component_information"
GENERAL_PATH = f"{METADATA_DIR}/general.json"
PARAMETERS_PATH = f"{METADATA_DIR}/parameters.json"
"""FTP paths of the two files (``ftp.normalize_path`` form)."""
FILE_FORMAT_VERSION = 1
"""``version`` of both files (what QGroundControl accepts, what PX4 writes)."""
PARAM_CATEGORY = "Standard"
URI_MAX_LEN = 99
"""COMPONENT_METADATA.uri is char[100] and must hold its terminating NUL."""
_TYPE_NAMES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "Uint8",
    mavlink.MAV_PARAM_TYPE_INT8: "Int8",
    mavlink.MAV_PARAM_TYPE_UINT16: "Uint16",
    mavlink.MAV_PARAM_TYPE_INT16: "Int16",
    mavlink.MAV_PARAM_TYPE_UINT32: "Uint32",
    mavlink.MAV_PARAM_TYPE_INT32: "Int32",
    mavlink.MAV_PARAM_TYPE_REAL32: "Float",
}
"""MAV_PARAM_TYPE -> parameter.schema.json ``type``."""
_PSEUDO_UNITS = frozenset({"bool", "enum"})
_BOOL_VALUES = ({"value": 0, "description": "Disabled"}, {"value": 1, "description": "Enabled"})
_MIN_FLOAT_DECIMALS = 3
_MAX_FLOAT_DECIMALS = 7


def mftp_uri(path: str, component_id: int) -> str:
    """``mftp://[;comp=<component_id>]/<path>``."""
    uri = f"mftp://[;comp={int(component_id)}]/{path.lstrip('/')}"
    if len(uri) > URI_MAX_LEN or not uri.isascii():
        raise ValueError(f"{uri!r}: a COMPONENT_METADATA uri is at most {URI_MAX_LEN} ASCII characters")
    return uri


def encode_json(obj: object) -> bytes:
    """The bytes served: compact, keys sorted, ASCII (so one object always gives the same file and CRC)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode("ascii")


def _fraction_digits(value: float) -> int:
    exponent = Decimal(repr(float(value))).as_tuple().exponent
    return max(0, -int(exponent))


def decimal_places(d: ParamDef) -> int:
    """Decimals to show: 0 for an int parameter; for a float one enough to show its default and range exactly
    (HOME_LAT_DEG's 47.397742: 6, MPC_R's minimum 1e-6: 6), at least 3 and at most 7 (a float32's digits)."""
    if d.is_int:
        return 0
    needed = max(_fraction_digits(v) for v in (d.default, d.min, d.max))
    return min(_MAX_FLOAT_DECIMALS, max(_MIN_FLOAT_DECIMALS, needed))


def parameter_entry(d: ParamDef) -> dict:
    """One parameter of the parameter file, from its declaration."""

    def number(v: float) -> int | float:
        return int(v) if d.is_int else float(v)

    entry: dict = {
        "name": d.name,
        "type": _TYPE_NAMES[WIRE_PARAM_TYPE],
        "shortDesc": d.description,
        "default": number(d.default),
        "min": number(d.min),
        "max": number(d.max),
        "decimalPlaces": decimal_places(d),
        "group": d.group,
        "category": PARAM_CATEGORY,
    }
    if d.unit and d.unit not in _PSEUDO_UNITS:
        entry["units"] = d.unit
    if d.is_int:
        entry["increment"] = 1
    if d.unit == "bool":
        entry["values"] = [dict(v) for v in _BOOL_VALUES]
    return entry


def parameter_metadata(defs: Sequence[ParamDef]) -> dict:
    """The parameter file (COMP_METADATA_TYPE_PARAMETER), every declared parameter in wire order."""
    return {"version": FILE_FORMAT_VERSION, "parameters": [parameter_entry(d) for d in defs]}


def general_metadata(parameters_uri: str, parameters_crc: int, firmware_version: Sequence[int]) -> dict:
    """The general file (COMP_METADATA_TYPE_GENERAL): which metadata there is, where, and its CRC."""
    return {
        "version": FILE_FORMAT_VERSION,
        "firmwareVersion": ".".join(str(int(v)) for v in firmware_version),
        "metadataTypes": [{"type": COMP_METADATA_TYPE_PARAMETER, "uri": parameters_uri, "fileCrc": parameters_crc}],
    }


@dataclass(frozen=True)
class ComponentMetadata:
    """The files (FTP path -> bytes) and what COMPONENT_METADATA and the general file say about them."""

    files: Mapping[str, bytes]
    general_uri: str
    general_crc: int
    parameters_uri: str
    parameters_crc: int


def build_component_metadata(defs: Sequence[ParamDef], component_id: int,
                             firmware_version: Sequence[int] = (0, 1, 0)) -> ComponentMetadata:
    """Both files from the declarations ``defs``, for the component ``component_id``."""
    parameters = encode_json(parameter_metadata(defs))
    parameters_uri, parameters_crc = mftp_uri(PARAMETERS_PATH, component_id), mavlink_crc32(parameters)
    general = encode_json(general_metadata(parameters_uri, parameters_crc, firmware_version))
    return ComponentMetadata(
        files={GENERAL_PATH: general, PARAMETERS_PATH: parameters},
        general_uri=mftp_uri(GENERAL_PATH, component_id),
        general_crc=mavlink_crc32(general),
        parameters_uri=parameters_uri,
        parameters_crc=parameters_crc,
    )


def component_metadata_message(meta: ComponentMetadata,
                               time_boot_ms: int) -> dialect.MAVLink_component_metadata_message:
    """COMPONENT_METADATA (397, generated dialect ``autopilot.gcs.dialect``): the vehicle's time (ms, wraps), the
    general file's CRC and its URI."""
    return dialect.MAVLink_component_metadata_message(int(time_boot_ms) & 0xFFFFFFFF, meta.general_crc,
                                                      meta.general_uri.encode("ascii"))
