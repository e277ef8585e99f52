"""Supervision of the drives: the causes for a quick stop (silence, heartbeats, faults, EMCY,
following error) judged on bus time, the enable state, latching.

A mixin of DriveMaster (par4_ros.drives.master), which owns the state it uses.
"""
from __future__ import annotations

import numpy as np

from . import cia402
from .cia402 import State
from .status import DriveStatus, Mode

# s: a receive thread that has not caught up with the bus for this long leaves the master blind
RECEIVE_BLIND_LIMIT = 1.0


def _name(drive: DriveStatus) -> str:
    """How causes name a drive (built only for a cause: the checks run every SYNC period)."""
    return f"drive {drive.node_id} ({drive.joint_name})"


class SupervisionMixin:
    """DriveMaster's safety checks."""

    def _latch(self, cause: str) -> None:
        # Caller holds the lock.
        if cause not in self.faults:
            self.faults.append(cause)
            self.fault_log.append((self._tick, self.clock(), cause))
            self._event("FAULT: " + cause)
            self.stop_count += 1
        elif self.mode != Mode.QUICK_STOP:
            self.stop_count += 1
        self.mode = Mode.QUICK_STOP
        self.player.clear()

    def _present_causes(self, now: float, for_reset: bool = False) -> list[str]:
        """Causes for a quick stop that exist right now (caller holds the lock). for_reset: leave out
        drive faults, which the fault reset itself clears."""
        causes = []
        if not self.booted:
            return causes
        # Silence is judged up to the receive horizon only: what happened on the bus later has not
        # been read yet, however late that is (see the module docstring).
        horizon = self._rx_horizon
        horizon_tick = self._tick_at(horizon)
        blind_limit = max(RECEIVE_BLIND_LIMIT, 2 * self.config.heartbeat_timeout)
        if self._running_time(max(horizon, self._boot_time), now) > blind_limit:
            # No duration in the text: a latched cause is kept once, and a thread that stays blind
            # would otherwise latch a new text (with a longer duration) every tick.
            causes.append(f"receive thread has not caught up with the bus for more than {blind_limit} s: "
                          f"no feedback from the drives")
        operating_mode = self.operating_mode
        for k, drive in enumerate(self.drives):
            # Counted in SYNCs sent: a stall of this process sends none, so it adds no silence.
            answered = drive.tpdo_tick
            silent_ticks = horizon_tick - answered
            if answered >= 0 and silent_ticks > self.config.tpdo_stale_periods:
                causes.append(f"{_name(drive)}: no TPDO for more than {self.config.tpdo_stale_periods} SYNC periods")
            elif answered < 0 and horizon_tick - self._boot_tick > self.config.tpdo_stale_periods + 2:
                causes.append(f"{_name(drive)}: no TPDO since start")
            if not self._heartbeat_alive(drive, horizon, strict=for_reset):
                causes.append(f"{_name(drive)}: heartbeat lost (none for {self.config.heartbeat_timeout} s)")
            if drive.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) and not for_reset \
                    and now >= self._reset_grace_until:
                causes.append(f"{_name(drive)}: drive in {drive.state.name}" +
                              (f", last EMCY {drive.last_emcy_text}" if drive.last_emcy_code else ""))
            # CSP confirmed while streaming: the drive shows mode 8 and follows the target (bit 12).
            # Judged on one SYNC's answers only (TPDO1: statusword, TPDO2: 0x6061): with one of them read and
            # the other not yet, a mode change would show as bit 12 alone.
            if self.mode == Mode.ENABLED and self._enabled_all and drive.state == State.OPERATION_ENABLED \
                    and drive.tpdo_tick > self._enable_tick + 1 and drive.mode_tick == drive.tpdo_tick \
                    and not for_reset:
                if drive.mode_display != operating_mode:
                    causes.append(f"{_name(drive)}: modes of operation display 0x6061 = {drive.mode_display}, not "
                                  f"{operating_mode} ({cia402.MODE_NAMES[operating_mode]}) while streaming")
                elif not drive.statusword & cia402.SW_FOLLOWS_COMMAND:
                    causes.append(f"{_name(drive)}: statusword bit 12 = 0 (0x{drive.statusword:04X}): the drive ignores "
                                  f"the target position")
            # Heartbeats sent before NMT start may still arrive just after it: one timeout of grace.
            if drive.last_heartbeat is not None and drive.nmt_state != "OPERATIONAL" \
                    and now - self._boot_time > self.config.heartbeat_timeout:
                causes.append(f"{_name(drive)}: NMT state {drive.nmt_state}")
        while self._emcy_pending and not for_reset:
            emergency = self._emcy_pending.pop(0)
            drive = self._by_node[emergency.node_id]
            self._latch(f"drive {drive.node_id} ({drive.joint_name}): EMCY {emergency.text}")
        over = getattr(self, "_following_over", None) or [0] * len(self.drives)
        for k, drive in enumerate(self.drives):
            # As a drive's following error time out (0x6066): the error must persist for
            # following_error_periods TPDO samples in a row (each paired with the target of the SYNC it
            # answers, see _answered_sync).
            persistent = over[k] >= self.config.following_error_periods
            if abs(drive.following_error) > self.config.following_error_limit and (persistent or for_reset):
                causes.append(f"drive {drive.node_id} ({drive.joint_name}): following error "
                              f"{drive.following_error:.4f} rad above {self.config.following_error_limit}")
        return causes

    def _heartbeat_alive(self, drive: DriveStatus, horizon: float, strict: bool = False) -> bool:
        """No heartbeat gap above the timeout up to `horizon`, the receive horizon (master clock).

        Silence counts only while this process ran (strict, for a reset: regardless): drives simulated
        here stall with it, and interfaces without receive timestamps see frames at processing time.
        Before the first heartbeat after boot: one timeout from the configuration."""
        if drive.last_heartbeat is None and not self.booted:
            return True
        last = self._boot_time if drive.last_heartbeat is None else max(drive.last_heartbeat, self._boot_time)
        silence = horizon - last if strict else self._running_time(last, horizon)
        return silence <= self.config.heartbeat_timeout

    def _running_time(self, since: float, until: float) -> float:
        """Time from since to until (master clock) outside the stalls of this process seen by the SYNC loop."""
        span = until - since
        for start, end in reversed(self._stall_spans):
            if end <= since:
                break  # spans are in time order
            span -= max(0.0, min(end, until) - max(start, since))
        return span

    def _update_enable_state(self) -> None:
        if self.mode == Mode.ENABLED:
            # Only TPDOs answering SYNCs after the request count (older ones may predate a quick stop).
            enabled = all(d.state == State.OPERATION_ENABLED and d.tpdo_tick > self._enable_tick + 1
                          for d in self.drives)
            if self._enabled_all and not enabled:
                bad = [f"{d.node_id}: {d.state.name}" for d in self.drives if d.state != State.OPERATION_ENABLED]
                self._latch("drive left OPERATION_ENABLED (" + ", ".join(bad) + ")")
            elif enabled and not self._enabled_all and np.all(
                    np.abs(self.commanded - [d.position for d in self.drives]) < self.config.start_tolerance):
                self._enabled_all = True
                self._event("all drives OPERATION_ENABLED")
        else:
            self._enabled_all = False
