"""Decoding of CANopen emergency (EMCY) messages: CiA 301 error classes and common CiA 402 codes."""
from __future__ import annotations

import struct
from dataclasses import dataclass

# Exact codes drives commonly send (CiA 402 / CiA 301); looked up before the class table.
EXACT_CODES = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit at the outputs",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature device",
    0x4310: "excess temperature drive",
    0x5441: "enable input (safe torque off) active",
    0x6320: "parameter error",
    0x7121: "motor blocked",
    0x7305: "incremental sensor 1 fault",
    0x7320: "position sensor fault",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8250: "RPDO timeout",
    0x8400: "velocity speed controller error",
    0x8611: "following error",
    0x8612: "reference limit",
    0xFF00: "device specific",
}

# Error classes by the high byte (CiA 301 table 21), then by the high nibble.
CLASS_BY_BYTE = {
    0x10: "generic error", 0x20: "current", 0x21: "current, device input side", 0x22: "current inside the device",
    0x23: "current, device output side", 0x30: "voltage", 0x31: "mains voltage", 0x32: "voltage inside the device",
    0x33: "output voltage", 0x40: "temperature", 0x41: "ambient temperature", 0x42: "device temperature",
    0x50: "device hardware", 0x60: "device software", 0x61: "internal software", 0x62: "user software",
    0x63: "data set", 0x70: "additional modules", 0x80: "monitoring", 0x81: "communication",
    0x82: "protocol error", 0x90: "external error", 0xF0: "additional functions", 0xFF: "device specific",
}

# Bits of the error register (0x1001), byte 2 of an EMCY.
ERROR_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication",
                       "device profile", "reserved", "manufacturer")


@dataclass(frozen=True)
class Emergency:
    node_id: int
    code: int
    register: int
    vendor: bytes
    text: str

    @property
    def is_reset(self) -> bool:
        """Code 0x0000 announces that the drive's errors are cleared."""
        return self.code == 0


def describe_code(code: int) -> str:
    """Human-readable text of an EMCY error code, e.g. 0x2310 -> 'continuous over-current (0x2310)'."""
    if code in EXACT_CODES:
        text = EXACT_CODES[code]
    elif (code >> 8) in CLASS_BY_BYTE:
        text = f"{CLASS_BY_BYTE[code >> 8]} error"
    elif ((code >> 8) & 0xF0) in CLASS_BY_BYTE:
        text = f"{CLASS_BY_BYTE[(code >> 8) & 0xF0]} error"
    else:
        text = "unknown error"
    return f"{text} (0x{code:04X})"


def decode(node_id: int, data: bytes) -> Emergency:
    """An EMCY frame's data (8 bytes: code u16, error register u8, 5 vendor bytes) -> Emergency.

    Raises ValueError for a frame of the wrong length (the caller counts it as malformed)."""
    if len(data) != 8:
        raise ValueError(f"EMCY from node {node_id}: expected 8 data bytes, got {len(data)}")
    code, register = struct.unpack_from("<HB", data)
    text = describe_code(code)
    flags = [name for bit, name in enumerate(ERROR_REGISTER_BITS) if register & (1 << bit)]
    if flags:
        text += f"; error register: {', '.join(flags)}"
    return Emergency(node_id, code, register, bytes(data[3:8]), text)


def encode(code: int, register: int, vendor: bytes = b"") -> bytes:
    """The 8 data bytes of an EMCY frame (used by the simulated drives)."""
    return struct.pack("<HB5s", code & 0xFFFF, register & 0xFF, vendor[:5])
