"""The position loop of a simulated CiA 402 drive (sim_drive.SimulatedDrive), on the drive's own clock.

A motor and arm model per joint (sim_motor.MotorModel: inertia, the dynamics core's actuator inertia;
arm gravity, viscous friction, a torque limit) under a PD position loop with torque feed-forward at an
internal rate of 4 kHz (in lock-step one period per SYNC; otherwise on the drive's own clock, fixed
steps up to each SYNC: advance_physics, _integrate). The reference moves at each segment's planned speed
(latched target minus the previous one, over the interpolation period), correcting its offset from the
previous target over two periods, so SYNC jitter does not jerk it. With extrapolation_time > 0 (off
lock-step) the speed reference is second order (the targets' speed plus their change of speed, continuous
from segment to segment, on the drive's own slot grid: _latch_extrapolating, _begin_segment) and a missed
SYNC is bridged: the reference goes on with the targets' last speed, acceleration and jerk
(extrapolated_speed) for up to extrapolation_time, then ramps down on the quick stop deceleration; the
next target is taken as the continuation of that extrapolation (SYNC slots counted on the drive's clock).
extrapolation_time 0: linear interpolation from each SYNC's arrival, a late SYNC bridged for at most half
a period, then the drive holds. When the torque limit is hit the arm lags and then overshoots.
In interpolated position mode (7) the records of the input buffer (ip_buffer.py) are taken one per
period on a grid locked to SYNC (_lock_to_sync, _run_buffered, _next_record). Over a gap the loop runs
on; an arm at rest holds at no cost (_holding_at_rest, _skip_slots).

PositionLoop is a mixin of SimulatedDrive, which owns the state it uses (q, qd, reference, the segment_*,
physics_time, slot_time, sync_grid, ip_buffer ...; see SimulatedDrive.__init__) and provides
interpolation_period, _quick_stop_deceleration and _brake.
"""
from __future__ import annotations

import math

from . import sim_drive_connection as connection
from .cia402 import State

__all__ = ["ACCELERATION_PEAK_DECAY", "INTERNAL_RATE_HZ", "JITTER_TOLERANCE", "MAX_CATCH_UP_S", "SLOT_EARLY",
           "SLOT_LOCK", "SYNC_ACQUISITION", "SYNC_LOCK_EARLY", "SYNC_LOCK_LATE", "PositionLoop"]

INTERNAL_RATE_HZ = 4000.0
# s of a gap (the bus process stalled) the loop runs through; beyond, the model's clock restarts (the
# drive has long come to rest: its loop holds, see _holding_at_rest, at no cost)
MAX_CATCH_UP_S = 60.0
JITTER_TOLERANCE = 0.5  # periods a segment is extrapolated when the next SYNC is late (no extrapolation)
SLOT_LOCK = 0.05  # fraction of a SYNC's offset from its slot the drive's slot grid moves by (extrapolation)
# The SYNC-locked grid of interpolated position mode (_lock_to_sync), where the grid alone times the
# records. A master's SYNC is never early, only late by its jitter: the grid locks to the earliest
# arrivals, so each SYNC finds its own boundary passed and the drive takes one record per SYNC, in step
# with the master's count. An early SYNC pulls the grid half way at once; a late one by this fraction
# only (0.05 of a 0.3 ms jitter moved the grid enough to stretch segments: 6 % more acceleration felt;
# 0.005 follows a clock drift of 1000 ppm within 0.5 ms).
SYNC_LOCK_EARLY = 0.5
SYNC_LOCK_LATE = 0.005
# SYNCs after NMT start over which the grid's phase is acquired: the earliest of (arrival - n periods) over
# the n-th SYNC received (a missed SYNC only makes the later ones look later), before the lock above
SYNC_ACQUISITION = 50
# A SYNC up to this fraction of a period before a slot of the drive's grid is that slot's; one later, up
# to a period late, is the slot before's: the master counts a SYNC as missed only a whole period late.
SLOT_EARLY = 0.1
ACCELERATION_PEAK_DECAY = 0.95  # per segment: how fast the extrapolation's acceleration bound forgets


class PositionLoop:
    """A simulated drive's position loop and interpolation (see the module docstring)."""

    def advance_physics(self, now: float, boundary: float | None = None, adjustment: float = 0.0) -> None:
        """Off lock-step: the drive's loop on its own clock up to `now` (whole steps; in interpolated
        position mode with the records of the slots passed, see _run_buffered)."""
        period = self.interpolation_period
        if self.ip_active:
            self._run_buffered(now, period, now if boundary is None else boundary, adjustment)
            return
        h = 1.0 / INTERNAL_RATE_HZ
        if self.physics_time is None or now - self.physics_time > MAX_CATCH_UP_S:
            self.physics_time = now - (period if self.physics_time is None else MAX_CATCH_UP_S)
        # (a SYNC on a step: that step); a gap in chunks of a period, so an arm at rest holds at no cost
        steps = max(0, int((now - self.physics_time) * INTERNAL_RATE_HZ + 1e-6))
        chunk = max(1, round(period * INTERNAL_RATE_HZ))
        while steps > 0:
            n = min(steps, chunk) if steps > 2 * chunk else steps
            self._integrate(n * h, period, n)
            self.physics_time += n * h
            steps -= n

    def _latch_extrapolating(self, previous_target: float, period: float, window: float) -> None:
        """A new target latched by a drive that extrapolates: the SYNC slots since the last target (on the
        drive's clock: a SYNC less than a period late is its slot's, see SLOT_EARLY) tell where the target
        sequence stood by now had it gone on as extrapolated; the new segment runs from there, so a
        master whose stream follows the bus clock through missed periods (its next target is where the
        drive already is) meets no jump, and neither does one that resends the last target.

        The segments run on the drive's own slot grid (its control cycle, locked to SYNC by a slow PLL),
        not from each SYNC's arrival: a SYNC a little late moves the grid by only SLOT_LOCK of its
        lateness, as in a drive synchronised to SYNC."""
        slots = max(1, int(self.segment_elapsed / period + SLOT_EARLY))
        if self.slot_time is None:
            self.slot_time, slots = self.physics_time, 1
        else:
            slot = self.slot_time + slots * period
            self.slot_time = slot + SLOT_LOCK * (self.physics_time - slot)
        self.segment_elapsed = self.physics_time - self.slot_time
        self._begin_segment(previous_target, period, window, slots)

    def _lock_to_sync(self, now: float, period: float) -> tuple[float, float]:
        """The drive's SYNC-locked grid, run from NMT operational on (a real drive's PLL locks before
        interpolation starts): (this SYNC's boundary on the grid, the grid's adjustment by it). A SYNC
        up to SLOT_EARLY of a period before a boundary is that boundary's, one later the boundary
        before's (the master counts a SYNC as missed only a whole period late)."""
        if self.sync_grid is None:
            self.sync_grid, self._sync_phase, self._syncs_acquired = now, now, 0
            return now, 0.0
        if self._syncs_acquired < SYNC_ACQUISITION:
            self._syncs_acquired += 1
            earliest = min(self._sync_phase, now - self._syncs_acquired * period)
            adjustment, self._sync_phase = earliest - self._sync_phase, earliest
            self.sync_grid = earliest + math.floor((now - earliest) / period + 1e-9) * period
            return self.sync_grid, adjustment
        boundary = self.sync_grid + math.floor((now - self.sync_grid) / period + SLOT_EARLY) * period
        offset = now - boundary
        adjustment = (SYNC_LOCK_EARLY if offset < 0 else SYNC_LOCK_LATE) * offset
        self.sync_grid = boundary + adjustment
        return boundary, adjustment

    def _run_buffered(self, now: float, period: float, boundary: float, adjustment: float) -> None:
        """Interpolated position mode: the loop runs up to `now` on the drive's clock, taking the next
        record from the input buffer at each boundary of its slot grid (one per interpolation period,
        whether a SYNC came or not: a SYNC or RPDO that is late or missing costs nothing while the
        buffer holds records). The grid is locked to SYNC (_lock_to_sync; `boundary` is this SYNC's on
        it, `adjustment` what the SYNC moved it by). An empty buffer at a boundary (or a record that arrived
        after it) is an underrun: the reference goes on as extrapolated_speed says (the last records'
        motion for extrapolation_time, then the quick stop deceleration down to rest); the records of
        the slots it passed are dropped when they come (_next_record), so the next one kept is the
        target of the slot it was sent for, as a CSP drive that extrapolates takes it."""
        if self.lockstep:
            self._integrate(period, period)
            self._next_record(math.inf, period)
            return
        h = 1.0 / INTERNAL_RATE_HZ
        if self.physics_time is None or now - self.physics_time > MAX_CATCH_UP_S:
            self.physics_time = now - (period if self.physics_time is None else MAX_CATCH_UP_S)
            self.slot_time = None  # (a clock restarted: the grid with it)
        if self.slot_time is None:
            # interpolation started with the RPDO before this SYNC (its record is there): this SYNC's
            # boundary is the first, as a CSP drive latches that RPDO's target at this SYNC
            self.slot_time = boundary - period
        while self.slot_time + period <= now + 1e-9:
            if not self.ip_buffer and self.segment_elapsed > period and self._holding_at_rest(period):
                self._skip_slots(int((now - self.slot_time) / period + 1e-9) - 1, period)
            boundary = self.slot_time + period
            # (the loop step nearest the boundary: the drive's interpolation starts on one of its ticks)
            steps = max(0, round((boundary - self.physics_time) * INTERNAL_RATE_HZ))
            self._integrate(steps * h, period, steps)
            self.physics_time += steps * h
            self.slot_time = boundary
            self._next_record(boundary, period)
        steps = max(0, int((now - self.physics_time) * INTERNAL_RATE_HZ + 1e-6))
        self._integrate(steps * h, period, steps)
        self.physics_time += steps * h
        self.slot_time += adjustment  # the boundaries ahead move with the grid

    def _holding_at_rest(self, period: float) -> bool:
        """Past a segment's end, its speed reference brought down to rest and the arm settled on it: the
        loop changes nothing until a target comes (over a gap it is not run step by step)."""
        if abs(self.qd) > 1e-5 or self.state != State.OPERATION_ENABLED:
            return False
        window = self.extrapolation_time
        if not (window > 0 or self.ip_active):
            return self.segment_elapsed > period * (1.0 + JITTER_TOLERANCE)
        v_end = self.planned_velocity + self.segment_acceleration * 0.5 * period  # (as _integrate's)
        return self.extrapolated_speed(v_end, self.segment_elapsed - period, window) == 0.0

    def _skip_slots(self, slots: int, period: float) -> None:
        """`slots` slots of a gap passed with the buffer empty and the arm held at rest: counted as the
        slot walk counts them (underruns, records owed), without running the loop through them."""
        if slots <= 0:
            return
        self.underrun_periods += slots
        self._slots_without_record += slots
        self._records_owed += slots
        self.slot_time += slots * period
        self.physics_time = max(self.physics_time, self.slot_time)
        self.segment_elapsed += slots * period

    def _next_record(self, boundary: float, period: float) -> None:
        record = self.ip_buffer.pop(boundary)
        while record is not None and self._records_owed:
            # The FIFO kept in step with the drive's slot count (as drives that synchronise their FIFO by
            # counting SYNCs): the records of slots that passed without theirs are dropped, so the one
            # taken is the record of this slot.
            self._records_owed -= 1
            self.ip_buffer.late += 1
            record = self.ip_buffer.pop(boundary)
        if record is None:
            self.underrun_periods += 1
            self._slots_without_record += 1
            self._records_owed += 1  # this slot's record, when it comes, is for a slot past: dropped
            return
        _, counts, torque = record
        previous_target = self.segment_end
        self.segment_end = self._direction * (counts - self._zero) / self._counts_per_rad
        if torque is not None:
            self.torque_offset = torque
        slots = 1 + self._slots_without_record
        self._slots_without_record = 0
        if self.physics_time is not None and not self.lockstep:
            self.segment_elapsed = self.physics_time - boundary
        else:
            self.segment_elapsed = 0.0
        self._begin_segment(previous_target, period, self.extrapolation_time, slots)

    def _begin_segment(self, previous_target: float, period: float, window: float, slots: int) -> None:
        """The speed reference of the segment to segment_end, `slots` periods after the last target
        (more than one: the periods between were bridged by extrapolated_speed)."""
        v0, a0 = self.planned_velocity, self.segment_acceleration
        expected, v_now = previous_target, v0
        if slots > 1:
            self.extrapolated_periods += slots - 1
            # Where the extrapolation (see extrapolated_speed) took the target sequence by now, and its
            # speed over the last period it bridged: integrated in the loop's steps (rare: after gaps only).
            # (an underrun in interpolated position mode: all of it, ramp-down included; a CSP drive past
            # its window is quick-stopped by the master)
            tau = (slots - 1) * period if self.ip_active else min((slots - 1) * period, window)
            # (the bridge ends at rest: a longer gap adds nothing to it, see extrapolated_speed)
            tau = min(tau, window + abs(self.extrapolated_speed(v0 + 0.5 * a0 * period, window, window))
                      / self._quick_stop_deceleration() + period)
            h = 1.0 / INTERNAL_RATE_HZ
            n = max(1, round(tau / h))
            speeds = [self.extrapolated_speed(v0 + 0.5 * a0 * period, (i + 0.5) * tau / n, window) for i in range(n)]
            expected = previous_target + sum(speeds) * tau / n
            last = max(1, round(period / (tau / n)))
            v_now = sum(speeds[-last:]) / len(speeds[-last:])
        planned = (self.segment_end - expected) / period
        # (the correction: against where the reference should be by now on the new segment)
        self.segment_velocity = planned + 0.5 * (expected + planned * self.segment_elapsed - self.reference) / period
        if slots == 1:
            speed = planned  # (the difference of two targets one period apart)
            acceleration = (planned - v_now) / period
            self.segment_jerk = (acceleration - a0) / period
        else:
            # The targets' motion over bridged periods from the targets alone, never from where the
            # extrapolation took the reference: the reference's miss (the new target minus `expected`) is
            # corrected by this segment's speed above, but taken as the targets' speed it would be
            # extrapolated over the next gap, its miss larger again: held targets (a stream paused over
            # missed periods) with SYNCs coming late again and again grew a one-count step into radians.
            # Their mean speed over the gap (at its middle) and the last segment's (half a period
            # before it) give the acceleration, and the speed at the new segment's middle; the jerk
            # over the gap is not known.
            mean = (self.segment_end - previous_target) / (slots * period)
            acceleration = (mean - v0) / (0.5 * (slots + 1) * period)
            speed = mean + acceleration * 0.5 * (slots - 1) * period
            self.segment_jerk = 0.0
        self.segment_acceleration = acceleration
        self.acceleration_peak = max(abs(acceleration), ACCELERATION_PEAK_DECAY * self.acceleration_peak)
        self.planned_velocity = speed

    def extrapolated_speed(self, v_end: float, tau: float, window: float) -> float:
        """The speed reference tau s past the segment's end (speed v_end there) while no SYNC comes: the
        last targets' acceleration goes on changing at their last jerk, within the largest acceleration
        they had of late (the plan is jerk-limited; beyond what it did, nothing is guessed), through rest
        if it goes there (a joint of the Par4 reverses mid-motion; at the end of a move the same error is
        small: it ends at rest, at small acceleration); after `window` it ramps down to rest on the quick
        stop deceleration."""
        a0, jerk, peak = self.segment_acceleration, self.segment_jerk, self.acceleration_peak
        t = min(tau, window)
        if jerk != 0.0:
            bound = math.copysign(peak, jerk)
            reach = (bound - a0) / jerk  # when the acceleration meets the bound
            if reach < 0.0:
                reach = 0.0
            if t <= reach:
                speed = v_end + a0 * t + 0.5 * jerk * t * t
            else:
                speed = v_end + a0 * reach + 0.5 * jerk * reach * reach + bound * (t - reach)
        else:
            speed = v_end + a0 * t
        if tau > window:
            deceleration = self._quick_stop_deceleration()
            speed = math.copysign(max(abs(speed) - deceleration * (tau - window), 0.0), speed)
        return speed

    def _integrate(self, dt: float, period: float, steps: int | None = None) -> None:
        """dt of physics: `steps` loop steps of 1 / INTERNAL_RATE_HZ (the drive's own clock), or in
        lock-step dt split into whole steps."""
        if self.state not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
            self._brake()
            return
        if self.segment_elapsed > period and steps and not self.lockstep and self._holding_at_rest(period):
            self.segment_elapsed += steps / INTERNAL_RATE_HZ  # (a gap: the loop holds the arm where it rests)
            return
        m = self.motor
        if steps is None:
            steps = max(1, round(dt * INTERNAL_RATE_HZ))
            h = dt / steps
        else:
            h = 1.0 / INTERNAL_RATE_HZ
        kp, kd, inertia, limit = m.stiffness, m.damping_gain, m.inertia, m.torque_limit
        gravity, friction = m.gravity_torque, m.viscous_friction
        feedforward = self._direction * self.torque_offset * self._torque_scale / 1000.0
        deceleration = self._quick_stop_deceleration()
        # Locals only inside the loop: it runs steps x drives times per SYNC.
        q, qd, torque, reference = self.q, self.qd, self.torque, self.reference
        quick_stop = self.state in connection.RAMPING  # (the fault reaction brakes on the same ramp)
        elapsed, segment_velocity, v = self.segment_elapsed, self.segment_velocity, self.quick_stop_velocity
        window = 0.0 if self.lockstep else self.extrapolation_time
        second_order = window > 0 or self.ip_active  # the speed reference (see below)
        horizon = period * (1.0 + JITTER_TOLERANCE) if not second_order else period
        planned, acceleration = self.planned_velocity, self.segment_acceleration
        # With extrapolation the speed reference is second order: segment_velocity + acceleration (elapsed -
        # period / 2), continuous from segment to segment (a segment's speed is the targets' half a period
        # back), extrapolated past the segment's end for a missed SYNC from v_end, the targets' speed there:
        # the segment's correction of the reference (segment_velocity - planned) ends with the segment, the
        # next target's segment corrects what is left. Carried on over a gap of n periods it would move
        # the reference by about n / 2 times the offset it corrects: SYNCs late by 5 periods or more again
        # and again would grow any offset without bound.
        v_end = planned + acceleration * 0.5 * period
        cos = math.cos
        samples = self.samples
        t = self.physics_time if self.physics_time is not None else 0.0
        every, count = self.sample_every, self.sample_count
        for _ in range(steps):
            if quick_stop:
                # The drive's own stop ramp; the master's targets are ignored.
                dv = math.copysign(min(abs(v), deceleration * h), v)
                velocity_reference, ff, step = v, 0.0, (v - dv / 2) * h
                v -= dv
            else:
                # The segment's speed; a SYNC that comes late: extrapolated (see the module docstring),
                # or without extrapolation bridged for up to half a period, after which the drive holds.
                elapsed += h
                if not second_order:
                    # no extrapolation: the segment's speed, then the drive holds
                    velocity_reference = segment_velocity if elapsed <= horizon else 0.0
                elif elapsed <= period:
                    velocity_reference = segment_velocity + acceleration * (elapsed - 0.5 * period)
                else:
                    # Missed SYNC: the last targets' motion goes on, then ramps down (extrapolated_speed).
                    velocity_reference = self.extrapolated_speed(v_end, elapsed - period, window)
                ff, step = feedforward, velocity_reference * h
            # Controller and plant at the same instant, then both advance by h.
            torque = kp * (reference - q) + kd * (velocity_reference - qd) + ff
            torque = min(max(torque, -limit), limit)
            qdd = (torque - friction * qd + gravity * cos(q)) / inertia
            q += (qd + 0.5 * qdd * h) * h
            qd += qdd * h
            reference += step
            if samples is not None:
                t += h
                count += 1
                if count >= every:
                    count = 0
                    samples[0].append(t)
                    samples[1].append(q)
        self.sample_count = count
        self.q, self.qd, self.torque, self.reference = q, qd, torque, reference
        self.quick_stop_velocity = v
        if not quick_stop:
            self.segment_elapsed = elapsed
