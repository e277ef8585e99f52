"""The input buffer of a simulated drive in interpolated position mode (CiA 402 mode 7), object 0x60C4.

What the object's sub-indices do here (CiA 402 object semantics; the values as maxon EPOS, Kollmorgen
AKD and Novanta drives document them: FIFO only, records counted in records):
- :01 maximum buffer size (ro): MAX_BUFFER_SIZE records;
- :02 actual buffer size (rw): records the buffer holds at most, 1..:01;
- :03 buffer organisation (rw): 0 = FIFO (a ring buffer, 1, is refused);
- :04 buffer position (rw): reads the records waiting; a write has no effect (as maxon's);
- :05 size of data record (wo), bytes: 4 = the position x1 (0x60C1:01) only; 6 = the position plus
  the torque offset 0x60B2 of the same RPDO (this simulated drive's record for a buffered feed-forward:
  the offset must act at the record's period, not the RPDO's; a real drive's record layout is in
  its manual);
- :06 buffer clear (wo): 0 clears the buffer and disables access to it (records written are dropped),
  1 enables access.

Records are consumed one per interpolation period (0x60C2) on the drive's own clock, its slot grid
locked to SYNC (sim_drive.SimulatedDrive). A record counts from its arrival: at a slot before it
came it is not there (an underrun), and the drive drops it when it comes (the FIFO stays in step with
the slot count). Overflowing records are dropped and counted (the master never sends more than its
lead, checked against :02 at boot).
"""
from __future__ import annotations

import collections
import math

MAX_BUFFER_SIZE = 64  # records (maxon EPOS: 64; AKD: 10; Novanta: 16)
RECORD_POSITION = 4            # bytes: x1 only
RECORD_POSITION_TORQUE = 6     # bytes: x1 and the torque offset
RECORD_SIZES = (RECORD_POSITION, RECORD_POSITION_TORQUE)
FIFO = 0

SUB_MAX_SIZE, SUB_ACTUAL_SIZE, SUB_ORGANISATION, SUB_POSITION, SUB_RECORD_SIZE, SUB_CLEAR = 1, 2, 3, 4, 5, 6


class InterpolationBuffer:
    """FIFO of (arrival time, position counts, torque offset per mille or None)."""

    def __init__(self) -> None:
        self.actual_size = MAX_BUFFER_SIZE
        self.record_size = RECORD_POSITION
        self.enabled = False  # access to the buffer (0x60C4:06 = 1)
        self._records: collections.deque = collections.deque()
        self.overflows = 0    # records dropped: buffer full
        self.dropped = 0      # records written while access was disabled
        self.late = 0         # records of slots the drive passed without them (dropped by the drive)

    def reset(self) -> None:
        """Power-on or reset application: the objects' defaults, the buffer empty, access disabled."""
        self.__init__()

    def __len__(self) -> int:
        return len(self._records)

    @property
    def carries_torque(self) -> bool:
        return self.record_size == RECORD_POSITION_TORQUE

    def push(self, arrival: float, position: int, torque: int | None) -> bool:
        if not self.enabled:
            self.dropped += 1
            return False
        if len(self._records) >= self.actual_size:
            self.overflows += 1
            return False
        self._records.append((arrival, position, torque if self.carries_torque else None))
        return True

    def pop(self, at: float = math.inf):
        """The oldest record if it had arrived by drive-clock time `at`, else None (an underrun)."""
        if self._records and self._records[0][0] <= at:
            return self._records.popleft()
        return None

    def clear(self) -> None:
        self._records.clear()

    # -- 0x60C4 ---------------------------------------------------------------------------------
    def check_write(self, subindex: int, value: int) -> bool:
        """Whether an SDO write of `value` to 0x60C4:`subindex` is accepted (False: value range abort);
        applies it when accepted."""
        if subindex == SUB_ACTUAL_SIZE:
            if not 1 <= value <= MAX_BUFFER_SIZE:
                return False
            self.actual_size = value
            while len(self._records) > value:
                self._records.pop()  # the newest ones no longer fit
        elif subindex == SUB_ORGANISATION:
            if value != FIFO:
                return False
        elif subindex == SUB_RECORD_SIZE:
            if value not in RECORD_SIZES:
                return False
            self.record_size = value
        elif subindex == SUB_CLEAR:
            if value not in (0, 1):
                return False
            if value == 0:
                self.clear()
            self.enabled = value == 1
        return True

    def read(self, subindex: int):
        """What an SDO read of 0x60C4:`subindex` gives (None: the stored value)."""
        if subindex == SUB_POSITION:
            return len(self._records)
        if subindex == SUB_ACTUAL_SIZE:
            return self.actual_size
        return None
