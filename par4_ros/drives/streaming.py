"""Streaming: the SYNC loop, setpoints from the playing trajectory, limits, following errors, and
accepting trajectories.

A mixin of DriveMaster (par4_ros.drives.master), which owns the state it uses.
"""
from __future__ import annotations

import gc
import math
import os
import struct
import sys
import threading
import time
from typing import Optional

import can
import numpy as np

from ..codes import Code
from . import cia402
from .cia402 import State
from .gripper import RPDO_COB_BASE, Switch, SwitchError, check_switch
from .playback import JointTrajectory, TrajectoryError, check_samples
from .status import Mode
from .units import INT16_MAX, INT16_MIN, INT32_MAX, INT32_MIN

SYNC_COB_ID = 0x080
SWITCH_INTERVAL = 0.0002  # s, see _sync_loop
RPDO_FORMAT = struct.Struct("<Hih")   # controlword, target position, torque offset
OUTPUTS_FORMAT = struct.Struct("<I")  # RPDO2 of the gripper's drive: 0x60FE:01 digital outputs


class StreamingMixin:
    """DriveMaster's SYNC loop and trajectory playback."""

    # SYNC ticks between two collections of the young generation by the SYNC thread, right after its
    # tick's work (0: none, the collector runs on its own). The bus process sets it and turns automatic
    # collection off (bus_process.YOUNG_COLLECTION_SPACING).
    young_collection_every = 0
    young_collected_at = 0.0  # monotonic time of the last such collection (the bus process's watchdog)
    _ticks_since_collection = 0

    def collect_young(self) -> None:
        gc.collect(0)
        self.young_collected_at = time.monotonic()

    def _after_tick_collection(self) -> None:
        """The SYNC thread's young collection once young_collection_every ticks have passed (both loops,
        this one's and kernel_sync's refill loop, call it after a tick's work)."""
        self._ticks_since_collection += 1
        if self._ticks_since_collection >= self.young_collection_every > 0:
            self._ticks_since_collection = 0
            self.collect_young()

    def submit_trajectory(self, times, positions, velocities=None, accelerations=None,
                          start_time: Optional[float] = None, received_time: Optional[float] = None,
                          source: str = "", stop_count: Optional[int] = None) -> tuple[Code, str]:
        """Check and queue a trajectory (arrays per joint in joint_0..3 order) to start at the monotonic
        start_time (None or past: now), sent by `source`. Returns (Code, message); nothing is queued
        unless SUCCESS. stop_count: this master's stop_count when the trajectory was sent; a halt,
        disable or fault since then refuses it (it was sent for the motion that stop ended)."""
        now = self.clock()
        received = now if received_time is None else received_time
        stamp = start_time
        if start_time is not None:
            start_time = self.player.stream_start_time(start_time, now)  # provisional, see below
        # The first time no target was sent for yet: now, or after the records already in the drives'
        # buffers (ip_buffered: a trajectory starting earlier is late, see buffered_stream.py).
        lead = self.record_lead
        try:
            late = start_time is not None and start_time < now + lead
            trajectory = JointTrajectory(times, positions, velocities, accelerations,
                                         start_time=now + lead if start_time is None or late else start_time,
                                         received_time=received, late=late, source=source)
            if trajectory.positions.shape[1] != len(self.drives):
                raise TrajectoryError(Code.INVALID_INPUT, f"trajectory: {trajectory.positions.shape[1]} joints, "
                                                          f"expected {len(self.drives)}")
            limits = self.limits
            check_samples(trajectory, self.config.sync_period, limits.position_min, limits.position_max,
                          limits.velocity_max, self.config.max_step_per_period)
            if self.config.feedforward == "full" and self.trajectory_torque_model is not None:
                # The full dynamic model is too slow per tick: evaluate it once per point.
                _, qd, qdd = trajectory.evaluate(trajectory.times)
                trajectory.torques = self.trajectory_torque_model(trajectory.times, trajectory.positions, qd, qdd)
            with self.lock:
                if stamp is not None:
                    # Where the stream plays it now: the SYNC loop may have paused the trajectory clock
                    # (missed periods) while the trajectory was being checked; it shifts under this lock.
                    now = self.clock()
                    start_time = self.player.stream_start_time(stamp, now)
                    late = start_time < now + lead
                    if start_time + trajectory.duration < received:
                        # Its end passed before it came (ros2_control's rule): its sender has given up on
                        # it by now, e.g. a goal aborted while this bridge's node was stopped. Judged at
                        # its arrival: the time this bridge took to check it is not the sender's lateness
                        # (a late trajectory plays from now on, see below).
                        age, length = received - start_time, trajectory.duration
                        raise TrajectoryError(Code.TIMED_OUT, f"trajectory ended {age - length:.3f} s before it "
                                                              f"arrived (its start {age:.3f} s ago, {length:.3f} s "
                                                              f"long): not played")
                    trajectory.start_time, trajectory.late = (now + lead if late else start_time), late
                unhomed = self.unhomed_joints()
                if self.config.require_homing and unhomed:
                    raise TrajectoryError(Code.NOT_HOMED, f"joint(s) {', '.join(unhomed)} not homed or calibrated "
                                                          f"(require_homing): call home (or calibrate) first")
                if self.mode != Mode.ENABLED or not self._enabled_all:
                    raise TrajectoryError(Code.DRIVE_FAULT, "drives not enabled" + (
                        " (fault: " + "; ".join(self.faults) + ")" if self.faults else ""))
                if stop_count is not None and stop_count != self.stop_count:
                    # Enabled again meanwhile: a halt after it is the last word
                    raise TrajectoryError(Code.DRIVE_FAULT, "a halt, disable or fault came after this trajectory "
                                                            "was sent: not played")
                expected = self._expected_position(trajectory.start_time)
                start, _, _ = trajectory.evaluate(0.0)
                gap = np.max(np.abs(start - expected))
                if gap > self.config.start_tolerance:
                    raise TrajectoryError(Code.JOINT_LIMITS, f"trajectory starts {gap:.4f} rad from the commanded "
                                                             f"position (start_tolerance {self.config.start_tolerance})")
                self.player.submit(trajectory)
                self.stats.trajectories_accepted += 1
                if late:
                    self.stats.trajectories_late += 1
                    if start_time is not None:
                        # Started after its (stream) stamp: the plan plays that much later from now on.
                        self.player.stream_delay += trajectory.start_time - start_time
        except TrajectoryError as error:
            with self.lock:
                self.stats.trajectories_rejected += 1
                self._event(f"trajectory rejected: {error}")
            return error.code, str(error)
        if not late:
            return Code.SUCCESS, ""
        return Code.SUCCESS, (f"late: started now, {1e3 * (trajectory.start_time - start_time):.0f} ms after its "
                              f"start time" if start_time is not None else "late: started now")

    def submit_gripper_switch(self, due: Optional[float], grip: bool, part_id: str = "",
                              source: str = "") -> tuple[bool, str]:
        """Schedule a gripper switch at plan-clock time `due` (monotonic; None: at the next SYNC), played
        on the stream's clock (plus its playback delay, as a trajectory's start). (accepted, message);
        nothing is scheduled unless accepted."""
        with self.lock:
            now = self.clock()
            try:
                if not self.gripper.enabled:
                    check_switch(self.gripper, now, now)  # raises: no gripper output
                if not self.booted:
                    raise SwitchError(f"drives not booted ({self.boot_error or 'boot pending'}): not switched")
                if due is None:
                    bus_due = now
                else:
                    bus_due = self.player.stream_time(due, now)
                    check_switch(self.gripper, bus_due, now)
                    # A timed switch belongs to the motion it was planned with: after a stop it would
                    # switch the valve by itself (a release mid-air). Only an immediate one is taken then.
                    if self.mode != Mode.ENABLED or self.faults:
                        raise SwitchError("drives " + ("stopped (fault: " + "; ".join(self.faults) + ")" if self.faults
                                                       else f"not enabled ({self.mode.value})")
                                          + ": a timed switch is refused after a stop (stamp 0 switches now)")
            except SwitchError as error:
                self._event(f"gripper switch refused: {error}")
                return False, str(error)
            self.outputs.add(Switch(bus_due, bool(grip), str(part_id)))
            self.outputs.planned = bus_due if due is None else due
            self._event(f"gripper {'grip' if grip else 'release'} {part_id} from {source or 'request'} at "
                        f"+{1e3 * (bus_due - now):.0f} ms")
        return True, f"{'grip' if grip else 'release'} in {1e3 * max(0.0, bus_due - now):.0f} ms"

    def sync_plan_time(self, when: Optional[float] = None, tick: Optional[int] = None) -> tuple[int, float, float]:
        """(tick, send time, plan-clock time) of the SYNC sent at or before master-clock time `when`, or of
        SYNC number `tick` (NaN times if it is older than the SYNCs kept): plan time = send time minus the
        stream delay and lateness recorded with it, the time of the plan its targets and outputs answer."""
        with self.lock:
            stamps = self._sync_stamps
            if not stamps:
                return -1, math.nan, math.nan
            if tick is not None:
                index = tick - stamps[0][1]
                sync = stamps[index] if 0 <= index < len(stamps) and stamps[index][1] == tick else None
            else:
                sync = self._sync_before(when)
            if sync is None:
                return -1, math.nan, math.nan
            stamp, tick = sync
            return tick, stamp, stamp - self._delay_at_tick(tick)

    def _expected_position(self, when: float) -> np.ndarray:
        trajectory = self.player.expected_at(when)
        if trajectory is None:
            return self.commanded.copy()
        return trajectory.evaluate(when - trajectory.start_time)[0]

    def start_sync(self) -> None:
        if self._sync_thread is not None and self._sync_thread.is_alive():
            return
        self._sync_stop = threading.Event()
        # sync_source kernel: a periodic task sends SYNC, this thread refills the buffers (kernel_sync.py)
        loop = self._refill_loop if self.kernel_sync else self._sync_loop
        self._sync_thread = threading.Thread(target=loop, name="can-master-sync", daemon=True)
        self._sync_thread.start()

    def stop_sync(self) -> None:
        self._stop_periodic_sync()  # first: no SYNC once the master stops (kernel_sync.py)
        if self._sync_thread is not None:
            self._sync_stop.set()
            self._sync_thread.join(timeout=2.0)
            self._sync_thread = None

    def _sync_thread_setup(self) -> None:
        # CPython hands the GIL over only every switch interval (5 ms by default), far longer than a
        # SYNC period: a waiting SYNC thread would miss periods behind the receive threads.
        if sys.getswitchinterval() > SWITCH_INTERVAL:
            sys.setswitchinterval(SWITCH_INTERVAL)
        if self.config.realtime_priority > 0:
            # Other processes on the machine (the other nodes, DDS) must not delay SYNC: real-time
            # scheduling for this thread only (Linux applies it to the calling thread).
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.config.realtime_priority))
                self._event(f"SYNC thread runs SCHED_FIFO priority {self.config.realtime_priority}")
            except (AttributeError, OSError) as error:
                self._event(f"real-time priority not available ({error}); SYNC runs with normal scheduling")

    def _sync_loop(self) -> None:
        self._sync_thread_setup()
        period, busy = self.config.sync_period, self.config.busy_wait
        clock, stop = self.clock, self._sync_stop
        start = clock()
        self.sync_deadlines = (start, period)  # this loop's deadlines: start + k * period
        k = 1
        while not stop.is_set():
            deadline = start + k * period
            remaining = deadline - clock()
            if remaining > busy:
                time.sleep(remaining - busy)
            while clock() < deadline:
                pass
            now = clock()
            late = now - deadline
            if late >= period:
                # This process did not run for a while (a stall of the whole interpreter, drives
                # simulated here included): silence on the bus during the stall does not count.
                skipped = int(late // period)
                with self.lock:
                    self._stall_spans.append((deadline, now))
                    self.stats.stalls.append(late)
                    bridged = self._missed(skipped, deadline)
                self.stats.missed_periods += skipped
                k += skipped
                late -= skipped * period
            else:
                bridged = False
            # Under the lock: snapshot() and stats() copy these deques from other threads (iterating a
            # deque that another thread appends to raises "deque mutated during iteration").
            with self.lock:
                self.stats.lateness.append(late)
            try:
                if bridged:
                    # The RPDOs waiting in the drives were sent for the first missed SYNC: fresh ones for
                    # this SYNC first (a synchronous RPDO takes the last value received before it).
                    self._send_catch_up(start + (k + 1) * period)
                self._tick_once(start + (k + 2) * period, scheduled=start + k * period, awake=now)
            except Exception as error:  # never let the loop die: stop the drives instead
                self.fault(f"internal error in the SYNC loop: {error!r}")
            k += 1
            self._after_tick_collection()

    def _missed(self, skipped: int, deadline: float) -> bool:
        """What `skipped` missed SYNC periods from `deadline` on do to the stream (caller holds the lock).

        Drives that extrapolate (extrapolation_periods > 0) went on with the last targets' motion: the
        stream follows the bus clock, so the next target is where they already are, and its step limit
        spans the missed periods too. A stall longer than their extrapolation while moving: they are
        ramping down on their own, the stream cannot be joined again, quick stop. Drives that hold (or
        lock-step simulated drives, paused with this process) and every stall while no trajectory plays:
        the trajectory clock pauses for the missed periods, the drives get the planned setpoint sequence
        late instead of a catch-up jump; under the lock, so a trajectory being submitted joins the
        stream on the same (shifted) clock. True if the drives bridged the periods (see _send_catch_up)."""
        if self.buffer_lead_periods > 0:
            return self._missed_buffered(skipped, deadline)  # records ahead in the drives (buffered_stream.py)
        period = self.config.sync_period
        moving = self.mode == Mode.ENABLED and self.player.continuing(deadline)
        if self.extrapolation_periods > 0 and moving:
            if skipped <= self.extrapolation_periods:
                self.stats.extrapolated_periods += skipped
                self._step_periods = 1 + skipped
                # The first TPDOs after the gap answer a target the drives have long passed (the one sent
                # for the first missed SYNC): no following-error sample of them.
                self._gap_tick = self._tick + 1
                return True
            self._latch(f"SYNC stalled {1e3 * (skipped + 1) * period:.1f} ms mid-motion, beyond the drives' "
                        f"extrapolation ({self.config.extrapolation_time * 1e3:.0f} ms): quick stop")
            return False
        self.player.shift(skipped * period)
        self.stats.playback_delay += skipped * period
        return False

    def _send_catch_up(self, evaluation_time: float) -> None:
        """After periods the drives bridged: the targets for the SYNC about to go out (evaluation_time: when
        the drives reach them), through the same limits as every target, before that SYNC."""
        with self.lock:
            if self.mode != Mode.ENABLED or not self._enabled_all:
                return
            controlwords, targets, torques, _ = self._setpoints(evaluation_time)
        _, error = self._send_setpoints(controlwords, targets, torques)
        if error is not None:
            self.stats.send_failures += 1
            self.fault(f"RPDO send failed: {error}")

    def _send_setpoints(self, controlwords, targets, torques):
        """One RPDO1 per drive (controlword, target position, torque offset): (the target counts sent, the
        last send error or None)."""
        counts = self._to_counts(targets)
        permille = self._to_permille(torques)
        failed = None
        pack, send = RPDO_FORMAT.pack, self._send
        for drive, controlword, count, torque in zip(self.drives, controlwords.tolist(), counts, permille):
            try:
                send(0x200 + drive.node_id, pack(controlword, count, torque))
            except (can.CanError, struct.error) as error:
                failed = error
        return np.array(counts), failed

    def _to_counts(self, targets) -> list:
        """units.JointScaling.position_to_counts in Python numbers, the same operations in the same order
        (numpy's per-call cost on four values is most of a SYNC tick's): a list of ints."""
        values = targets.tolist()
        if not all(map(math.isfinite, values)):
            return self.scaling.position_to_counts(targets).tolist()  # (what numpy makes of them)
        return [round(zero + direction * q * per_radian)
                for q, (direction, zero, per_radian, _) in zip(values, self._rx_scale)]

    def _to_permille(self, torques) -> list:
        """units.JointScaling.torque_to_permille likewise (0 without feed-forward)."""
        if torques is None:
            return [0] * len(self.drives)
        values = torques.tolist()
        if not all(map(math.isfinite, values)):
            return self.scaling.torque_to_permille(torques).tolist()
        return [min(max(round(1000.0 * direction * tau / rated), INT16_MIN), INT16_MAX)
                for tau, (direction, rated) in zip(values, self._tx_torque)]

    def _tick_once(self, evaluation_time: float, scheduled: float | None = None, awake: float | None = None) -> None:
        """One SYNC period: SYNC, safety, setpoints, RPDOs. evaluation_time: when the drives reach the
        targets sent now; scheduled: when this SYNC was due; awake: when the SYNC loop woke for it and
        accounted for the stalls of this process up to then."""
        with self.lock:
            self._tick += 1  # before the SYNC goes out: TPDOs answering it carry this tick
            self.stats.ticks += 1
            # Safety first, on what answered the previous SYNCs (before this SYNC's answers arrive). Judged
            # at the loop's wake-up: a stall of this process after it (a SIGSTOP, a host that took the CPU
            # between the two clock reads) is no silence of the receive thread; the next tick sees it as a
            # stall. (Judged on the clock now, the receive thread was found blind after one such stop.)
            for cause in self._present_causes(self.clock() if awake is None else awake):
                self._latch(cause)
            # As late as possible before the send: this is the drives' measurement instant too.
            stamp = self.clock()
            self._sync_stamps.append((stamp, self._tick))
            # What the drives measure at this SYNC answers targets timed on the schedule, so a SYNC
            # that goes out late (by less than a period: more is a missed period, and shifts the
            # stream) is that much further from its plan time too.
            late = max(0.0, stamp - scheduled) if scheduled is not None else 0.0
            self._sync_delays.append((self._tick, self.player.stream_delay + late))
            # Sent under the lock: the threads that would take the interpreter between the stamp and the
            # send (receive, requests) wait for this lock, so the stamp stays the SYNC's time.
            try:
                sent_at = self._send(SYNC_COB_ID, b"")
                # An interface that says when the frame went on the bus (our virtual bus, on the monotonic
                # clock) gives the SYNC's time itself, preemptions between stamp and send included.
                if isinstance(sent_at, float) and self.clock is time.monotonic and stamp <= sent_at:
                    stamp = sent_at
                    self._sync_stamps[-1] = (stamp, self._tick)
                    late = max(0.0, stamp - scheduled) if scheduled is not None else 0.0
                    self._sync_delays[-1] = (self._tick, self.player.stream_delay + late)
            except can.CanError as error:
                self.stats.send_failures += 1
                self.fault(f"SYNC send failed: {error}")
        self._after_sync(stamp, evaluation_time, scheduled)

    def _after_sync(self, stamp: float, evaluation_time: float, scheduled: float | None) -> None:
        """The rest of a SYNC period once its SYNC is out at `stamp`: heartbeat, setpoints, RPDOs."""
        # The master's heartbeat (the drives consume it, 0x1016): from the SYNC thread, so a master
        # whose SYNC loop stops (frozen, killed) also stops its heartbeat, and the drives stop themselves.
        heartbeat = self.config.master_heartbeat_period
        if heartbeat > 0 and stamp >= self._next_master_heartbeat:
            self._next_master_heartbeat = max(self._next_master_heartbeat + heartbeat, stamp)
            try:
                self._send(0x700 + self.config.master_node_id, bytes([0x05]))
            except can.CanError:
                pass  # the next SYNC reports a bus that does not send
        with self.lock:
            self._update_enable_state()
            if self.buffered:
                records, trajectory = self._buffered_setpoints(evaluation_time)  # (buffered_stream.py)
            else:
                *record, trajectory = self._setpoints(evaluation_time)
                records = (record,)
        failed = counts = controlwords = None  # (no record at all: a tick of nothing to send)
        for controlwords, targets, torques in records:
            counts, error = self._send_setpoints(controlwords, targets, torques)
            failed = error or failed
        if self.gripper.enabled:
            # The gripper's output as it must be at the next SYNC (a synchronous RPDO takes effect then).
            next_sync = (scheduled if scheduled is not None else stamp) + self.config.sync_period
            state = self.outputs.state_at(next_sync)
            word = (self._output_base | self.gripper.mask) if state else self._output_base
            node = self.drives[self.gripper.joint].node_id
            try:
                self._send(RPDO_COB_BASE + node, OUTPUTS_FORMAT.pack(word))
            except (can.CanError, struct.error) as error:
                failed = error
        sent_time = self.clock()
        if failed is not None:
            self.stats.send_failures += 1
            self.fault(f"RPDO send failed: {failed}")
        if counts is not None:
            for listener in self.rpdo_listeners:
                listener(self._tick, counts, controlwords, sent_time)
        if trajectory is not None and trajectory.received_time is not None and not getattr(trajectory, "_first_sent", False):
            trajectory._first_sent = True
            with self.lock:
                self.stats.latencies.append(sent_time - trajectory.received_time)

    def _setpoints(self, when: float):
        """Controlwords, targets (rad), feed-forward torques for this tick (caller holds the lock)."""
        controlwords, actual = self._tick_controls()
        return (controlwords, *self._targets_at(when, actual))

    def _tick_controls(self):
        """The part of a tick's setpoints that is the tick's, not a record's: (controlwords, the drives'
        measured positions), and the following errors of the latest TPDOs (caller holds the lock)."""
        n = len(self.drives)
        actual = np.array([d.position for d in self.drives])
        controlwords = np.zeros(n, dtype=int)
        for k, drive in enumerate(self.drives):
            if self.mode == Mode.ENABLED:
                controlwords[k] = cia402.controlword_towards(drive.state, True)
            elif self.mode == Mode.QUICK_STOP:
                controlwords[k] = cia402.quick_stop_controlword(drive.state)
            elif self.mode == Mode.HOMING and k in self._homing_joints:
                controlwords[k] = cia402.controlword_towards(drive.state, True)
                if drive.state == cia402.State.OPERATION_ENABLED and self._homing_started.get(k):
                    controlwords[k] |= cia402.CW_HOMING_START
            else:
                controlwords[k] = cia402.controlword_towards(drive.state, False)
            if self._fault_reset_ticks > 0 and drive.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                controlwords[k] = cia402.CW_FAULT_RESET
        self._fault_reset_ticks = max(0, self._fault_reset_ticks - 1)
        # Following error of the latest TPDO against the target its drive was tracking then.
        self._measure_following_errors(actual)
        return controlwords, actual

    def _targets_at(self, when: float, actual: np.ndarray):
        """Targets (rad), feed-forward torques and the trajectory playing for evaluation time `when`, through
        the limits (caller holds the lock)."""
        n = len(self.drives)
        torques = None
        trajectory = None
        if self.mode == Mode.ENABLED and self._enabled_all:
            trajectory = self.player.active_at(when)
            middle = None  # the trajectory half a period earlier (for the torque feed-forward)
            if trajectory is not None:
                t = when - trajectory.start_time
                if trajectory.torques is None and self.torque_model is not None:
                    q, qd, qdd = trajectory.evaluate(t)
                    middle = trajectory.evaluate(t - 0.5 * self.config.sync_period)
                else:
                    q, qd, qdd = trajectory.evaluate(t)
            else:
                q, qd, qdd = self.commanded.copy(), np.zeros(n), np.zeros(n)
            q = np.where(np.isfinite(q), q, actual)
            precomputed = None
            if trajectory is not None and trajectory.torques is not None:
                precomputed = trajectory.torque_at(when - 0.5 * self.config.sync_period - trajectory.start_time)
            if precomputed is not None:
                torques = precomputed
            elif self.torque_model is not None:
                # The drive applies the offset over the period that ends at `when`: take its middle.
                if middle is not None:
                    qm, qdm, qddm = middle
                else:
                    qm, qdm, qddm = q, qd, qdd
                torques = np.asarray(self.torque_model(qm, qdm, qddm), dtype=float)
                torques = np.where(np.isfinite(torques), torques, 0.0)
            targets = self._limit(q)
            self._targets.append((self._tick, targets.copy()))
        else:
            # Not enabled: the target follows the arm (step-limited too), so enabling never jumps.
            if np.all(np.isfinite(actual)):
                follow = actual
                if self.mode == Mode.ENABLED:
                    # Enabling: a drive already OPERATION_ENABLED holds the target sent when it was first
                    # seen enabled (if that is where its arm was, else the arm's position: the drive holds
                    # there itself; never a pull towards a target far away). Were the target to follow the arm,
                    # the arm would creep by its static position error (gravity over the loop stiffness)
                    # each period until all four are enabled, and the stream would start from there:
                    # the longer enabling takes, the further.
                    holds = self._enable_holds
                    if holds.get("tick") != self._enable_tick:
                        holds.clear()
                        holds["tick"] = self._enable_tick
                    for k, drive in enumerate(self.drives):
                        if drive.state == State.OPERATION_ENABLED and k not in holds:
                            near = abs(self.commanded[k] - actual[k]) <= self.config.start_tolerance
                            holds[k] = float(self.commanded[k]) if near else float(actual[k])
                    follow = np.array([holds.get(k, actual[k]) for k in range(n)])
                targets = self._limit(follow, count=False)
            else:
                targets = np.where(np.isfinite(self.commanded), self.commanded, 0.0)
            self._targets.append((self._tick, None))
        self.commanded = targets
        self.commanded_torque = torques if torques is not None else np.zeros(n)
        self._playing = trajectory
        return targets, torques, trajectory

    def _limit(self, q: np.ndarray, count: bool = True) -> np.ndarray:
        """Clip to the joint limits and to max_step_per_period from the last target sent.

        In Python numbers: the same comparisons as numpy's minimum and maximum (NaN, which never
        compares, goes through both as it does there), at a fraction of their per-call cost on four
        values (this runs every SYNC period, and for every record ahead)."""
        limits = self.limits
        low, high = limits.position_min, limits.position_max
        wanted = q.tolist()
        limited = [min(max(x, low), high) for x in wanted]
        previous = self.commanded.tolist()
        if all(map(math.isfinite, previous)):
            # After periods the drives bridged by extrapolation, the step spans them all (the drives went
            # on meanwhile); otherwise one period's.
            step = self.config.max_step_per_period * self._step_periods
            self._step_periods = 1
            limited = [min(max(x, p - step), p + step) for x, p in zip(limited, previous)]
        # Counts must fit int32 (they do for any sane scaling; never send a wrapped value, nor a NaN).
        for x, (direction, zero, per_radian, _) in zip(limited, self._rx_scale):
            counts = zero + direction * x * per_radian
            if not math.isfinite(counts) or not INT32_MIN <= round(counts) <= INT32_MAX:
                limited = previous
                break
        if count and any(abs(x - w) > 1e-12 for x, w in zip(limited, wanted)):
            self.stats.clamped_setpoints += 1
        return np.array(limited, dtype=float)

    def _measure_following_errors(self, actual: np.ndarray) -> None:
        if self.mode != Mode.ENABLED or not self._enabled_all:
            for drive in self.drives:
                drive.following_error = 0.0
            return
        targets = dict(self._targets)
        if getattr(self, "_following_over", None) is None:
            self._following_over = [0] * len(self.drives)  # consecutive TPDO samples above the window
            self._following_sample = [None] * len(self.drives)
        for k, drive in enumerate(self.drives):
            reference = targets.get(drive.tpdo_tick - 2)
            if reference is None or not math.isfinite(actual[k]):
                continue
            drive.following_error = float(reference[k] - actual[k])
            if drive.tpdo_tick == self._following_sample[k]:
                continue  # no new TPDO from this drive: the same sample must not count twice
            if drive.tpdo_tick == self._gap_tick:
                continue  # it answers a target from before bridged missed periods (_missed)
            self._following_sample[k] = drive.tpdo_tick
            exceeded = abs(drive.following_error) > self.config.following_error_limit
            self._following_over[k] = self._following_over[k] + 1 if exceeded else 0
