"""The object dictionary of a simulated CiA 402 drive (sim_drive.SimulatedDrive): the communication
profile's objects, the CiA 402 objects the bridge uses (CSP and interpolated position mode), and which
of them map into PDOs."""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import canopen
from canopen import objectdictionary as odlib

from canopen.sdo import SdoAbortedError

from . import cia402, ip_buffer
from .gripper import BIT_MASK_SUB, DIGITAL_OUTPUTS, PHYSICAL_OUTPUTS_SUB

# Objects the simulated drive maps into PDOs: index -> (struct format, data type).
MAPPABLE = {
    cia402.CONTROLWORD: ("<H", odlib.UNSIGNED16),
    cia402.STATUSWORD: ("<H", odlib.UNSIGNED16),
    cia402.TARGET_POSITION: ("<i", odlib.INTEGER32),
    cia402.TORQUE_OFFSET: ("<h", odlib.INTEGER16),
    cia402.POSITION_ACTUAL: ("<i", odlib.INTEGER32),
    cia402.VELOCITY_ACTUAL: ("<i", odlib.INTEGER32),
    cia402.TORQUE_ACTUAL: ("<h", odlib.INTEGER16),
    cia402.MODES_OF_OPERATION_DISPLAY: ("<b", odlib.INTEGER8),
    DIGITAL_OUTPUTS: ("<I", odlib.UNSIGNED32),  # sub 1 only (MAPPABLE_SUB)
    cia402.INTERPOLATION_DATA_RECORD: ("<i", odlib.INTEGER32),  # sub 1 (x1): appended to the input buffer
}
# the sub-index that maps (others: 0)
MAPPABLE_SUB = {DIGITAL_OUTPUTS: PHYSICAL_OUTPUTS_SUB, cia402.INTERPOLATION_DATA_RECORD: 1}
RPDO_WRITABLE = (cia402.CONTROLWORD, cia402.TARGET_POSITION, cia402.TORQUE_OFFSET, DIGITAL_OUTPUTS,
                 cia402.INTERPOLATION_DATA_RECORD)
OPERATING_MODES = (cia402.MODE_CSP, cia402.MODE_IP)  # 0x6060 values the simulated drive accepts
N_PDO = 4  # RPDO1..4, TPDO1..4
ABORT_CANNOT_MAP = 0x06040041
ABORT_PDO_TOO_LONG = 0x06040042


def _variable(name, index, subindex, data_type, default, access="rw", mappable=False):
    var = odlib.ODVariable(name, index, subindex)
    var.data_type = data_type
    var.default = default
    var.access_type = access
    var.pdo_mappable = mappable
    return var


def build_object_dictionary(node_id: int, rated_torque_mnm: int) -> canopen.ObjectDictionary:
    """The object dictionary of one simulated drive (communication profile + CiA 402 objects)."""
    od = canopen.ObjectDictionary()
    od.node_id = node_id
    u8, u16, u32, i8, i16, i32 = (odlib.UNSIGNED8, odlib.UNSIGNED16, odlib.UNSIGNED32,
                                  odlib.INTEGER8, odlib.INTEGER16, odlib.INTEGER32)
    od.add_object(_variable("Device type", 0x1000, 0, u32, cia402.DEVICE_TYPE_SERVO, "ro"))
    od.add_object(_variable("Error register", 0x1001, 0, u8, 0, "ro"))
    od.add_object(_variable("Producer heartbeat time", 0x1017, 0, u16, 0))
    # Stored only (the strict drive in the tests acts on them; these drives model the arm).
    od.add_object(_variable("Communication cycle period", 0x1006, 0, u32, 0))
    od.add_object(_variable("Synchronous window length", 0x1007, 0, u32, 0))
    consumer = odlib.ODArray("Consumer heartbeat time", 0x1016)
    consumer.add_member(_variable("Highest sub-index", 0x1016, 0, u8, 4, "ro"))
    for sub in range(1, 5):
        consumer.add_member(_variable(f"Consumer heartbeat time {sub}", 0x1016, sub, u32, 0))
    od.add_object(consumer)
    od.add_object(_variable("Abort connection option code", cia402.ABORT_CONNECTION_OPTION, 0, i16, 1))
    od.add_object(_variable("Following error time out", cia402.FOLLOWING_ERROR_TIMEOUT, 0, u16, 0))
    od.add_object(_variable("Max torque", cia402.MAX_TORQUE, 0, u16, 3000))
    od.add_object(_variable("Max motor speed", cia402.MAX_MOTOR_SPEED, 0, u32, 10000))
    od.add_object(_variable("Supported drive modes", cia402.SUPPORTED_DRIVE_MODES, 0, u32,
                                cia402.SUPPORTED_CSP | cia402.SUPPORTED_IP, "ro"))
    limits = odlib.ODRecord("Software position limit", cia402.SOFTWARE_POSITION_LIMIT)
    limits.add_member(_variable("Highest sub-index", cia402.SOFTWARE_POSITION_LIMIT, 0, u8, 2, "ro"))
    limits.add_member(_variable("Min position limit", cia402.SOFTWARE_POSITION_LIMIT, 1, i32, -2 ** 31))
    limits.add_member(_variable("Max position limit", cia402.SOFTWARE_POSITION_LIMIT, 2, i32, 2 ** 31 - 1))
    od.add_object(limits)
    identity = odlib.ODRecord("Identity", 0x1018)
    for sub, (name, value) in enumerate((("Highest sub-index", 4), ("Vendor-ID", 0x00000050),
                                         ("Product code", 0x00000402), ("Revision", 1), ("Serial", node_id))):
        identity.add_member(_variable(name, 0x1018, sub, u8 if sub == 0 else u32, value, "ro"))
    od.add_object(identity)
    for k in range(N_PDO):
        for comm_index, map_index, base in ((0x1400 + k, 0x1600 + k, 0x200), (0x1800 + k, 0x1A00 + k, 0x180)):
            comm = odlib.ODRecord(f"PDO communication {comm_index:04X}", comm_index)
            comm.add_member(_variable("Highest sub-index", comm_index, 0, u8, 5, "ro"))
            comm.add_member(_variable("COB-ID", comm_index, 1, u32, (base + 0x100 * k + node_id) | 0x80000000))
            comm.add_member(_variable("Transmission type", comm_index, 2, u8, 1))
            comm.add_member(_variable("Event timer", comm_index, 5, u16, 0))
            od.add_object(comm)
            mapping = odlib.ODRecord(f"PDO mapping {map_index:04X}", map_index)
            mapping.add_member(_variable("Number of entries", map_index, 0, u8, 0))
            for sub in range(1, 9):
                mapping.add_member(_variable(f"Entry {sub}", map_index, sub, u32, 0))
            od.add_object(mapping)
    # CiA 402 digital outputs: sub 1 the outputs (RPDO-mappable), sub 2 the bit mask (0 at power on: an
    # output follows sub 1 only once its bit is enabled here).
    outputs = odlib.ODArray("Digital outputs", DIGITAL_OUTPUTS)
    outputs.add_member(_variable("Highest sub-index", DIGITAL_OUTPUTS, 0, u8, 2, "ro"))
    outputs.add_member(_variable("Physical outputs", DIGITAL_OUTPUTS, PHYSICAL_OUTPUTS_SUB, u32, 0, mappable=True))
    outputs.add_member(_variable("Bit mask", DIGITAL_OUTPUTS, BIT_MASK_SUB, u32, 0))
    od.add_object(outputs)
    record = odlib.ODArray("Interpolation data record", cia402.INTERPOLATION_DATA_RECORD)
    record.add_member(_variable("Highest sub-index", cia402.INTERPOLATION_DATA_RECORD, 0, u8, 1, "ro"))
    record.add_member(_variable("Parameter x1", cia402.INTERPOLATION_DATA_RECORD, 1, i32, 0, mappable=True))
    od.add_object(record)
    od.add_object(_variable("Interpolation sub mode select", cia402.INTERPOLATION_SUB_MODE, 0, i16, 0))
    configuration = odlib.ODRecord("Interpolation data configuration", cia402.INTERPOLATION_DATA_CONFIGURATION)
    for sub, (name, data_type, default, access) in enumerate((
            ("Highest sub-index", u8, 6, "ro"), ("Maximum buffer size", u32, ip_buffer.MAX_BUFFER_SIZE, "ro"),
            ("Actual buffer size", u32, ip_buffer.MAX_BUFFER_SIZE, "rw"), ("Buffer organisation", u8, 0, "rw"),
            ("Buffer position", odlib.UNSIGNED16, 0, "rw"), ("Size of data record", u8, ip_buffer.RECORD_POSITION, "wo"),
            ("Buffer clear", u8, 0, "wo"))):
        configuration.add_member(_variable(name, cia402.INTERPOLATION_DATA_CONFIGURATION, sub, data_type, default, access))
    od.add_object(configuration)
    for index, (fmt, data_type) in MAPPABLE.items():
        if index in (DIGITAL_OUTPUTS, cia402.INTERPOLATION_DATA_RECORD):
            continue
        od.add_object(_variable(f"0x{index:04X}", index, 0, data_type, 0,
                                "rw" if index in RPDO_WRITABLE else "ro", mappable=True))
    od.add_object(_variable("Quick stop option code", cia402.QUICK_STOP_OPTION, 0, i16, 2))
    od.add_object(_variable("Modes of operation", cia402.MODES_OF_OPERATION, 0, i8, 0))
    od.add_object(_variable("Following error window", cia402.FOLLOWING_ERROR_WINDOW, 0, u32, 0xFFFFFFFF))
    od.add_object(_variable("Motor rated torque", cia402.RATED_TORQUE, 0, u32, rated_torque_mnm, "ro"))
    od.add_object(_variable("Quick stop deceleration", cia402.QUICK_STOP_DECELERATION, 0, u32, 0))
    period = odlib.ODRecord("Interpolation time period", cia402.INTERPOLATION_PERIOD)
    period.add_member(_variable("Highest sub-index", cia402.INTERPOLATION_PERIOD, 0, u8, 2, "ro"))
    period.add_member(_variable("Interpolation time period value", cia402.INTERPOLATION_PERIOD, 1, u8, 1))
    period.add_member(_variable("Interpolation time index", cia402.INTERPOLATION_PERIOD, 2, i8, -3))
    od.add_object(period)
    return od


@dataclass
class _PdoLayout:
    """A valid PDO as the drive packs or unpacks it."""

    cob_id: int
    entries: list  # [(index, struct format)]
    size: int
    deadline: float = 0.0  # s, an RPDO's event timer (deadline monitoring, sim_drive_connection); 0 off
    codec: struct.Struct = field(init=False, repr=False)  # the whole frame at once (runs at every SYNC)

    def __post_init__(self) -> None:
        self.codec = struct.Struct("<" + "".join(fmt.lstrip("<") for _, fmt in self.entries))


def check_mapping(local, map_index: int, count: int) -> None:
    """A PDO mapping's entry count written (sub 0): its entries must map, within 8 bytes."""
    if count > 8:
        raise SdoAbortedError(ABORT_PDO_TOO_LONG)
    bits = 0
    for sub in range(1, count + 1):
        entry = local.sdo[map_index][sub].raw
        index, subindex, length = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        if (index not in MAPPABLE or struct.calcsize(MAPPABLE[index][0]) * 8 != length
                or subindex != MAPPABLE_SUB.get(index, 0)):
            raise SdoAbortedError(ABORT_CANNOT_MAP)
        if map_index < 0x1A00 and index not in RPDO_WRITABLE:
            raise SdoAbortedError(ABORT_CANNOT_MAP)
        bits += length
    if bits > 64:
        raise SdoAbortedError(ABORT_PDO_TOO_LONG)


def pdo_layout(local, comm_index: int, map_index: int) -> _PdoLayout | None:
    """A valid PDO's layout from its communication and mapping objects (None: not valid)."""
    cob_id = local.sdo[comm_index][1].raw
    if cob_id & 0x80000000:
        return None
    entries = []
    for sub in range(1, local.sdo[map_index][0].raw + 1):
        index = local.sdo[map_index][sub].raw >> 16
        entries.append((index, MAPPABLE[index][0]))
    size = sum(struct.calcsize(fmt) for _, fmt in entries)
    deadline = local.sdo[comm_index][5].raw / 1000.0 if 0x1400 <= comm_index < 0x1600 else 0.0
    return _PdoLayout(cob_id & 0x7FF, entries, size, deadline)
