"""Streaming to drives in interpolated position mode with an input buffer (can.yaml drive_mode:
ip_buffered; the drive side: ip_buffer.py and sim_drive.SimulatedDrive).

A mixin of DriveMaster (par4_ros.drives.master), next to StreamingMixin's SYNC loop. What it does:
- Time alignment: record j is the plan at slot j's end on the bus clock (the SYNC schedule), as a CSP
  target is; each drive takes one record per interpolation period (0x60C2) on its own clock, locked
  to SYNC. After SYNC k the master sends every record from the last one sent up to slot k + 2 + lead,
  so the buffer holds `lead` periods ahead: a stall of the SYNC thread (no SYNC, no RPDO) up to the
  lead costs the arm nothing, and the next tick sends the records it missed. A late RPDO costs nothing
  either while the buffer holds the records before it (the FIFO keeps the order).
- An underrun (a stall longer than the lead, or a late RPDO to an empty buffer: while enabling, one
  record per tick): the drive extrapolates (extrapolation_time), then ramps down on its quick stop
  deceleration; it drops the records of the slots it passed when they come (its FIFO in step with its
  slot count), and the master sends every record, so the next one kept is the target of the slot it
  was sent for. Mid-motion, a stall beyond lead plus extrapolation quick-stops (the drives are ramping
  down on their own).
- Records carry the torque feed-forward of their own period (0x60C4:05 = 6), not the RPDO's.
- Not streaming (enabling, disabled, quick stop, homing): one record per tick at the usual time, as a
  CSP target; the drives clear their buffers whenever interpolation stops (halt, quick stop, fault,
  disable), so a restart plays nothing old. Streaming starts by filling the buffer to the lead.
- Replacing a trajectory: the records already sent stand. A trajectory (a jerk-limited stop
  replacing a stream) starting before the newest record is late: it starts after the records sent
  (submit_trajectory's horizon), so its start must match where the old one is then (start_tolerance),
  else it is refused (and the bridge node quick-stops on a refused replacement). Planners that stop
  more than lead + 2 periods ahead (the runner stops a cancel timing.start_delay ahead and a fault
  50 ms ahead) never meet this. Every record
  goes through the same limits as a CSP target (joint limits, max_step_per_period from the record
  before it).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from . import cia402
from .status import Mode

# records the drive's buffer must hold beyond the lead: the record of the slot in progress, one sent
# before the drive took its slot's (a SYNC a little early), and one to spare
BUFFER_MARGIN = 3


class BufferedStreamMixin:
    """DriveMaster's records ahead for drives in interpolated position mode."""

    # The tick's controlwords and following errors computed once for all its records (False: for each
    # record, as before: the reference test_drives_tick.py compares the frames with)
    share_tick_controls = True

    @property
    def buffered(self) -> bool:
        return self.config.drive_mode == "ip_buffered"

    @property
    def operating_mode(self) -> int:
        """0x6060 the drives run while streaming."""
        return cia402.MODE_IP if self.buffered else cia402.MODE_CSP

    @property
    def record_lead(self) -> float:
        """s the records go ahead of the drives (0: CSP, or lock-step drives)."""
        return self.buffer_lead_periods * self.config.sync_period

    def _buffered_setpoints(self, evaluation_time: float):
        """([(controlwords, targets, torques)] oldest first, the trajectory of the newest) for this tick
        (caller holds the lock). evaluation_time: the end of the slot the drives take next."""
        period = self.config.sync_period
        streaming = self.mode == Mode.ENABLED and self._enabled_all
        lead = self.buffer_lead_periods if streaming else 0
        first = evaluation_time
        if streaming and self._record_time is not None and self.buffer_lead_periods > 0:
            first = self._record_time + period  # every record, those of slots past too (see the docstring)
        # Lock-step drives (no lead, factory.py) take one record per SYNC and pause with this process: a
        # stall passed no slot of theirs and the stream paused for it (_missed), so this tick's record is
        # the only one due. The records of the missed periods as well (7-21 at a 20 ms stall) queued in
        # their FIFOs and left them that many periods behind: a following-error fault mid-move.
        count = round((evaluation_time + lead * period - first) / period) + 1
        records, trajectory = [], None
        # _setpoints appends one entry per record to _targets; one per tick is kept (below)
        kept = list(self._targets) if streaming else None
        controlwords = None
        for i in range(max(0, count)):
            when = first + i * period
            # The tick's part (controlwords, following errors) once for all its records: done again it
            # gives the same (the same drive states and TPDOs), unless a fault reset's countdown runs,
            # which counts records, as it always did.
            if controlwords is None or self._fault_reset_ticks > 0 or not self.share_tick_controls:
                controlwords, actual = self._tick_controls()
                if self.mode == Mode.ENABLED:
                    controlwords = np.where(controlwords == cia402.CW_ENABLE_OPERATION,
                                            controlwords | cia402.CW_ENABLE_IP, controlwords)
            targets, torques, trajectory = self._targets_at(when, actual)
            records.append((controlwords, targets, torques))
            if streaming:
                self._records.append((when, targets))  # (_setpoints' own array, never changed in place)
        if streaming and records:
            self._record_time = first + (count - 1) * period
            # Following errors: the target each drive reaches at the SYNC after next is the record of
            # evaluation_time, sent ahead (one entry per tick, as CSP's).
            self._targets.clear()
            self._targets.extend(kept)
            self._targets.append((self._tick, self._record_at(evaluation_time)))
        elif not streaming:
            self._record_time = None
            self._records.clear()
        return records, trajectory

    def _record_at(self, when: float) -> Optional[np.ndarray]:
        half = 0.5 * self.config.sync_period
        for time_, targets in reversed(self._records):
            if abs(time_ - when) < half:
                return targets
        return None

    def _missed_buffered(self, skipped: int, deadline: float) -> bool:
        """`skipped` missed periods with records ahead (caller holds the lock; see _missed). Mid-motion
        the buffers covered up to the lead, and an underrun beyond it up to the drives'
        extrapolation: the stream goes on on the bus clock (no pause; the next tick sends what was
        missed, every one: the drives drop those of slots they passed). Longer: quick stop. Idle: the trajectory clock pauses, as CSP's."""
        moving = self.mode == Mode.ENABLED and self.player.continuing(deadline)
        if not moving:
            self.player.shift(skipped * self.config.sync_period)
            self.stats.playback_delay += skipped * self.config.sync_period
            return False
        covered = self.buffer_lead_periods
        if skipped <= covered + self.extrapolation_periods:
            self.stats.buffered_periods += min(skipped, covered)
            self.stats.extrapolated_periods += max(0, skipped - covered)
            if skipped > covered:
                self._gap_tick = self._tick + 1  # its TPDOs answer an extrapolation, not a record
            return False
        self._latch(f"SYNC stalled {1e3 * (skipped + 1) * self.config.sync_period:.1f} ms mid-motion, beyond the "
                    f"drives' buffer ({1e3 * self.record_lead:.0f} ms) and extrapolation "
                    f"({self.config.extrapolation_time * 1e3:.0f} ms): quick stop")
        return False
