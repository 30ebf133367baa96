"""The test-cell recording contract (version 1.2), as files shipped with the project.

The contract belongs to the test cell (its description: ``docs/contracts/recording-format.md``);
copies live in ``ingest/contract/`` so that nothing is read from outside the project at run time:

- ``testcell.proto``: protobuf schemas, and ``testcell.fds`` its compiled
  ``FileDescriptorSet`` (what an MCAP ``protobuf`` schema record carries), made with
  ``python -m grpc_tools.protoc -I. --descriptor_set_out=testcell.fds testcell.proto``
  in ``ingest/contract/`` (``tests/test_architecture.py`` checks that they agree);
- ``testcell.dbc``: the CAN database;
- ``testpoint.schema.json``: the JSON schema of ``/automation/point``.
"""

from __future__ import annotations

import functools
import json
import sys
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

if TYPE_CHECKING:
    import cantools

CONTRACT_VERSION = 1

PRESSURE_TOPIC = "/indicating/pressure"
CAN_TOPIC = "/can/frames"
AUTOMATION_TOPIC = "/automation/point"

PRESSURE_SCHEMA = "testcell.v1.PressureCycle"
CAN_SCHEMA = "testcell.v1.CanFrame"
AUTOMATION_SCHEMA = "testcell.v1.TestPoint"

DBC_ATTACHMENT_NAME = "testcell.dbc"
DBC_MEDIA_TYPE = "application/x-dbc"

TEST_METADATA_KEYS = ("test_id", "test_type", "egr_mode", "cell_id", "engine_id", "started_at")
ENGINE_METADATA_KEYS = (
    "cylinders",
    "bore_mm",
    "stroke_mm",
    "conrod_mm",
    "compression_ratio",
    "firing_order",
    "evo_deg",
    "ivc_deg",
)
# Contract 1.2: the optional metadata record ``probes``, the cell's probe sheet (nominal values), per location
PROBE_LOCATIONS = ("turbine_inlet_", "runner_")
PROBE_NUMBERS = ("sheath_mm", "immersion_mm", "pipe_id_mm", "boss_length_mm")  # lengths, mm, positive
PROBE_CHOICES = {"junction": ("exposed", "grounded", "insulated"), "sheath_material": ("inconel600", "ss316", "ss310")}
TEST_TYPES = ("steady", "steps", "wltp", "free")
EGR_MODES = ("closed", "nominal")
POINT_KINDS = ("nominal", "SOI", "EGR", "p_int", "p_rail")

# Ids that carry a 4-bit AliveCounter (the engine ECU's, bus 0).
ALIVE_COUNTER_IDS = (0x100, 0x101, 0x102, 0x200)
# Nominal transmit period of each DBC id, seconds.
CAN_PERIOD_S = {
    0x100: 0.010,
    0x101: 0.010,
    0x102: 0.010,
    0x200: 0.100,
    0x300: 0.100,
    0x301: 0.100,
    0x302: 0.010,
    0x303: 0.010,
    0x304: 0.100,
}
# Ids sent only by cells that have the equipment (contract 1.1: 0x304 TC_AirFuel, the laboratory air-flow and
# fuel-mass meters); every other id is sent by every cell that records CAN.
OPTIONAL_CAN_IDS = (0x304,)


def probe_sheet(metadata: dict[str, dict[str, str]]) -> tuple[dict[str, float | str] | None, list[str]]:
    """The probe sheet (contract 1.2, metadata ``probes``) parsed: lengths as floats in mm, the junction and the
    sheath material as their names, every key optional; and what was wrong with it, one message per key
    ignored (a value that is not a positive number or not one of the contract's names, a key the contract does
    not define). (None, []) for a recording without the record (contract 1.1, or a cell with no sheet)."""
    record = metadata.get("probes")
    if record is None:
        return None, []
    sheet: dict[str, float | str] = {}
    problems = []
    for key, raw in record.items():
        prefix = next((p for p in PROBE_LOCATIONS if key.startswith(p)), None)
        field = key[len(prefix):] if prefix else None
        value = str(raw).strip()
        if field in PROBE_NUMBERS:
            try:
                number = float(value)
            except ValueError:
                number = float("nan")
            if not (number > 0.0 and number < 1e4):
                problems.append(f"metadata probes: {key}={raw!r} is not a positive length in mm: ignored")
                continue
            sheet[key] = number
        elif field in PROBE_CHOICES:
            if value.lower() not in PROBE_CHOICES[field]:
                problems.append(f"metadata probes: {key}={raw!r} is not one of {', '.join(PROBE_CHOICES[field])}: ignored")
                continue
            sheet[key] = value.lower()
        else:
            problems.append(f"metadata probes: {key!r} is not a key of contract 1.2 (prefix {' or '.join(PROBE_LOCATIONS)} "
                            f"before {', '.join(PROBE_NUMBERS + tuple(PROBE_CHOICES))}): ignored")
    return sheet, problems


def contract_dir() -> Path:
    """The folder of the shipped contract files (``ingest/contract/``)."""
    return Path(str(resources.files("resotherm.ingest").joinpath("contract")))


def contract_file(name: str) -> Path:
    """Path of one shipped contract file (``testcell.dbc``, ``testcell.proto`` ...)."""
    return contract_dir() / name


def dbc_text() -> str:
    """The project's copy of the DBC, as text (the contract says: plain ASCII)."""
    return contract_file("testcell.dbc").read_text(encoding="ascii")


def import_cantools():
    """cantools, imported only where CAN is decoded (not in every worker), without python-can's MF4 log support.

    cantools imports python-can, whose ``can.io.mf4`` imports asammdf, and with it pandas, whenever asammdf is
    installed (it is: ``results.mf4``): four fifths of cantools' import time (measured 0.9 s against 4.1 s on a
    busy 2-core machine). We read no MF4 log through python-can, so asammdf is hidden while cantools loads;
    ``reports.mdf4`` imports it as usual later."""
    if "cantools" in sys.modules:
        return sys.modules["cantools"]
    hide = "asammdf" not in sys.modules
    if hide:
        sys.modules["asammdf"] = None  # an ImportError for python-can's optional import
    try:
        import cantools
    finally:
        if hide:
            sys.modules.pop("asammdf", None)
    return cantools


@functools.cache
def dbc_database() -> cantools.database.can.Database:
    """The project's copy of the DBC parsed by cantools."""
    return import_cantools().database.load_string(dbc_text(), database_format="dbc")


def file_descriptor_set_bytes() -> bytes:
    """Serialized ``FileDescriptorSet`` of ``testcell.proto`` (the MCAP schema data)."""
    return contract_file("testcell.fds").read_bytes()


def automation_schema_bytes() -> bytes:
    """The JSON schema of ``/automation/point`` as bytes (the MCAP schema data)."""
    return contract_file("testpoint.schema.json").read_bytes()


@functools.cache
def automation_schema() -> dict:
    return json.loads(automation_schema_bytes())


def message_classes_from_fds(fds_bytes: bytes) -> dict[str, type]:
    """Build protobuf message classes from a serialized ``FileDescriptorSet``.

    Returns a mapping from full message name (``testcell.v1.PressureCycle``) to class.
    A fresh descriptor pool is used so that schemas from different files never clash.
    """
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    for file_proto in fds.file:
        pool.Add(file_proto)
    classes = {}
    for file_proto in fds.file:
        package = file_proto.package
        for message_proto in file_proto.message_type:
            full_name = f"{package}.{message_proto.name}" if package else message_proto.name
            classes[full_name] = message_factory.GetMessageClass(
                pool.FindMessageTypeByName(full_name)
            )
    return classes


@functools.cache
def contract_message_classes() -> dict[str, type]:
    """Message classes of the project's own copy of the contract."""
    return message_classes_from_fds(file_descriptor_set_bytes())
