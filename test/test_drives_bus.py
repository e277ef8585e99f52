"""DriveMaster against the simulated CiA 402 drives on a virtual bus: boot, playback, safety, garbage."""
import threading
import time

import can
import numpy as np
import pytest
from drives_fixtures import MODEL, BusMonitor, RpdoRecorder, bridge, quintic_move, wait_until

from par4_ros.codes import Code
from par4_ros.drives import cia402
from par4_ros.drives.cia402 import State
from par4_ros.drives.master import BootError, Mode
from par4_ros.drives.playback import JointTrajectory
from par4_ros.drives.sim_drive import FastVirtualBus

LIMITS = MODEL.limits
STALL = 0.006  # s: a longer gap of the SYNC loop makes a tracking measurement meaningless


def sim_position(drive):
    with drive.lock:
        return drive.q


def enabled_states(master):
    return all(d.state == State.OPERATION_ENABLED for d in master.drives)


# -- boot ---------------------------------------------------------------------------------------
def test_boot_configures_every_drive_and_leaves_them_disabled():
    with bridge() as (master, sims):
        recorder = RpdoRecorder(master)
        for drive in sims.drives.values():
            assert drive.mode == cia402.MODE_CSP
            assert drive.interpolation_period == pytest.approx(0.002)
            assert drive.heartbeat_time == pytest.approx(0.02)
            assert drive.nmt_state == 0x05
            assert [e[0] for e in drive.rpdo_layouts[0x200 + drive.node_id].entries] == [0x6040, 0x607A, 0x60B2]
            assert [[e[0] for e in t.entries] for t in drive.tpdo_layouts] == [[0x6041, 0x6064, 0x6077], [0x606C, 0x6061]]
        assert wait_until(lambda: all(d.tpdo_count > 5 and d.heartbeat_ok for d in master.drives))
        snapshot = master.snapshot()
        assert all(d.nmt_state == "OPERATIONAL" and d.mode_display == 8 for d in snapshot["drives"])
        assert all(abs(d.position - 0.6) < 1e-6 for d in snapshot["drives"])
        # Never enabled without an explicit enable: drives stay SWITCH_ON_DISABLED, no enable command sent.
        time.sleep(0.05)
        assert all(d.state == State.SWITCH_ON_DISABLED for d in master.drives)
        assert recorder.records and all((words & 0x0F != 0x0F).all() for _, _, words, _ in recorder.records)
        assert all(d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values())
        code, message = master.submit_trajectory(*quintic_move(master.commanded, [0.1] * 4, 0.2)[:2])
        assert code == Code.DRIVE_FAULT and "not enabled" in message


def test_missing_drive_is_reported_by_node_id_without_hanging():
    start = time.monotonic()
    with bridge(boot=False, sim_node_ids=[1, 2, 3], boot_timeout=0.2) as (master, sims):
        with pytest.raises(BootError, match=r"\[4\]"):
            master.boot()
        assert time.monotonic() - start < 2.0
        assert not master.booted and "4" in master.boot_error
        ok, message = master.enable()
        assert not ok and "not booted" in message
        ok, message = master.reset_fault()  # retries the boot: still missing
        assert not ok and "[4]" in message


def test_misconfigured_rated_torque_fails_boot_with_the_drive_named():
    with bridge(boot=False) as (master, sims):
        master.scaling.rated_torque[2] = 5.0  # the master expects another motor on joint_2
        with pytest.raises(BootError, match="node id 3.*0x6076"):
            master.boot()


# -- playback -----------------------------------------------------------------------------------
def without_stalls(measure, attempts=8):
    """Run measure(master, sims) -> result until a run sees no stall of this process (a stall of the
    interpreter, frequent on a loaded 2-core machine, is what the benchmark measures, not the control)."""
    for _ in range(attempts):
        result, stalled = measure()
        if not stalled:
            return result
        print("retrying: stalls of", stalled, "s")
    pytest.skip("every attempt saw the interpreter stall for more than a SYNC period (machine too loaded)")


def test_drives_follow_a_trajectory_and_hold_at_its_end():
    def measure():
        with bridge(enable=True) as (master, sims):
            stalls = len(master.stats.stalls)
            q0 = master.commanded.copy()
            t, p, v, a = quintic_move(q0, [0.3, -0.2, 0.25, 0.1], 0.4)
            reference = JointTrajectory(t, p, v, a)
            start = time.monotonic() + 0.02
            code, message = master.submit_trajectory(t, p, v, a, start_time=start)
            assert code == Code.SUCCESS, message
            errors = []
            while time.monotonic() < start + 0.5:
                now = time.monotonic()
                actual = np.array([sim_position(d) for d in sims.drives.values()])
                playing = master.player.expected_at(now)  # its start moves if periods were missed
                begin = playing.start_time if playing is not None else start
                errors.append(np.max(np.abs(actual - reference.evaluate(now - begin)[0])))
                time.sleep(0.003)
            assert wait_until(lambda: np.allclose([sim_position(d) for d in sims.drives.values()], p[-1], atol=1e-3),
                              2.0), master.faults
            # Held at the end: the targets on the bus stay at the last point.
            assert wait_until(lambda: np.allclose(master.commanded, p[-1], atol=1e-9), 0.5)
            assert not master.faults and enabled_states(master)
            assert master.stats.latencies  # the first RPDO of the trajectory was timed
            return errors, [s for s in list(master.stats.stalls)[stalls:] if s > STALL]

    errors = without_stalls(measure)
    assert np.percentile(errors, 90) < 0.01, np.percentile(errors, [50, 90, 100])
    assert np.max(errors) < 0.03


def test_no_trajectory_holds_the_position_at_enable():
    with bridge(enable=True) as (master, sims):
        recorder = RpdoRecorder(master)
        time.sleep(0.05)
        counts = np.array([c for _, c, _, _ in recorder.records])
        assert len(counts) > 5 and np.all(counts == counts[0])
        assert np.allclose(master.scaling.counts_to_position(counts[0]), 0.6, atol=1e-6)


def tracking_error(feedforward, torque_limit=0.0, delta=0.8, duration=0.15):
    """(90th percentile of |reference - actual| inside the simulated drives during a fast move, peak
    lag, overshoot beyond the goal)."""
    def measure():
        with bridge(enable=True, feedforward=feedforward, sim_torque_limit=[torque_limit] * 4,
                    following_error_limit=0.5) as (master, sims):
            stalls = len(master.stats.stalls)
            q0 = master.commanded.copy()
            t, p, v, a = quintic_move(q0, [delta] * 4, duration)
            start = time.monotonic() + 0.02
            code, message = master.submit_trajectory(t, p, v, a, start_time=start)
            assert code == Code.SUCCESS, message
            errors, overshoot = [], 0.0
            while time.monotonic() < start + duration + 0.25:
                for k, drive in enumerate(sims.drives.values()):
                    with drive.lock:  # a consistent state, not one in the middle of an integration
                        error, q = abs(drive.reference - drive.q), drive.q
                    errors.append(error)
                    overshoot = max(overshoot, (q - p[-1, k]) * np.sign(delta))
                time.sleep(0.001)
            assert not master.faults, master.faults
            errors = np.array(errors[: len(errors) * 2 // 3])  # the move itself, not the rest after it
            return (np.percentile(errors, 90), np.max(errors), overshoot), \
                [s for s in list(master.stats.stalls)[stalls:] if s > STALL]

    return without_stalls(measure)


def test_feedforward_reduces_following_error():
    # 0.8 rad in 0.1 s: up to 460 rad/s^2, 38 N.m of inertial torque the position loop alone must build.
    without, _, _ = tracking_error("none", duration=0.1)
    with_ff, _, _ = tracking_error("actuator", duration=0.1)
    assert with_ff < 0.5 * without, (with_ff, without)


def test_torque_limit_causes_lag_then_overshoot():
    # The paper's Fig. 9: when the motors saturate the arm falls behind, then overshoots the goal.
    # 0.4 rad in 80 ms needs about 30 N.m at the peak; with 20 N.m the drive saturates.
    _, _, overshoot_free = tracking_error("actuator", delta=0.4, duration=0.08)
    _, lag, overshoot_saturated = tracking_error("actuator", torque_limit=20.0, delta=0.4, duration=0.08)
    assert lag > 0.02
    assert overshoot_saturated > 0.02 and overshoot_saturated > 10 * max(overshoot_free, 1e-4), \
        (overshoot_saturated, overshoot_free)


def test_trajectory_checks():
    with bridge(enable=True) as (master, sims):
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [1.2] * 4, 0.3)  # beyond joint_position_max 1.5 and fast
        code, message = master.submit_trajectory(t, p, v, a)
        assert code == Code.JOINT_LIMITS and ("outside" in message or "speed" in message)
        t, p, v, a = quintic_move(q0 + 0.1, [0.1] * 4, 0.3)  # does not start at the held position
        code, message = master.submit_trajectory(t, p, v, a)
        assert code == Code.JOINT_LIMITS and "starts" in message
        code, message = master.submit_trajectory([0, 0.1], [[0.6, 0.6, 0.6]] * 2)
        assert code == Code.INVALID_INPUT
        code, message = master.submit_trajectory([0, 0.1], [[0.6, 0.6, 0.6, np.nan]] * 2)
        assert code == Code.INVALID_INPUT
        t, p, v, a = quintic_move(q0, [0.05] * 4, 1.0)
        code, message = master.submit_trajectory(t, p, v, a, start_time=time.monotonic() - 0.3)
        assert code == Code.SUCCESS and "late" in message and master.stats.trajectories_late == 1
        assert master.stats.trajectories_rejected == 4 and not master.faults


def test_a_trajectory_that_ended_before_it_arrived_is_refused_and_nothing_moves():
    """ros2_control's rule (its joint trajectory controller refuses a trajectory "that ends in the past"):
    a stamped trajectory whose end has passed when it arrives was meant for a moment that is gone. Met
    on the real stack: the bridge node's process stopped 3 s, the trajectory node aborted its goal
    (no joint_states) and sent its stop; on SIGCONT the bridge took the goal's first piece, 2.45 s
    late, and the arm moved a cycle at 3.7 rad/s after the goal had ended, until the empty trajectory
    quick-stopped it mid-motion. A trajectory late by less than its duration still plays from its
    arrival (test_trajectory_checks)."""
    with bridge(enable=True) as (master, sims):
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.3] * 4, 0.5)
        rejected = master.stats.trajectories_rejected
        code, message = master.submit_trajectory(t, p, v, a, start_time=time.monotonic() - 2.45)
        assert code == Code.TIMED_OUT, (code, message)
        assert "ended" in message and "\n" not in message, message
        assert master.stats.trajectories_rejected == rejected + 1 and master.stats.trajectories_accepted == 0
        time.sleep(0.3)  # (the move would be half-way by now)
        assert np.allclose(master.commanded, q0)
        assert np.allclose([sim_position(d) for d in sims.drives.values()], q0, atol=1e-3)
        assert not master.faults and master.mode.name == "ENABLED"


def test_a_trajectory_whose_end_passes_while_it_is_checked_is_late_not_refused():
    """The rule above is judged at the trajectory's arrival (received_time), not after this bridge's own
    checks: under load the full feed-forward's per-point torques took 0.2 s, and a trajectory that had
    arrived in time was refused as "ended 0.010 s before it arrived"."""
    with bridge(enable=True) as (master, sims):
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.3] * 4, 0.5)
        now = time.monotonic()
        # Arrived 0.8 s ago, 0.2 s after its start: its end (0.3 s after the arrival) had not passed then.
        code, message = master.submit_trajectory(t, p, v, a, start_time=now - 1.0, received_time=now - 0.8)
        assert code == Code.SUCCESS, (code, message)
        assert master.stats.trajectories_late >= 1


def test_random_trajectories_never_put_unsafe_setpoints_on_the_bus():
    rng = np.random.default_rng(7)
    with bridge(enable=True) as (master, sims):
        monitor = BusMonitor(master.config.channel, master.config.node_ids)
        accepted = 0
        for _ in range(25):
            q0 = master._expected_position(time.monotonic() + 0.01)
            n = int(rng.integers(2, 12))
            times = np.sort(rng.uniform(0.0, 0.15, n)) + np.arange(n) * 1e-3
            positions = q0 + np.cumsum(rng.normal(0, 0.3, (n, 4)), axis=0) * (rng.random() < 0.7)
            positions[0] = q0 + rng.normal(0, 0.01, 4)
            velocities = rng.normal(0, 3, (n, 4)) if rng.random() < 0.5 else None
            code, _ = master.submit_trajectory(times, positions, velocities, None,
                                               start_time=time.monotonic() + rng.uniform(-0.01, 0.03))
            accepted += code == Code.SUCCESS
            time.sleep(float(rng.uniform(0.0, 0.03)))
        time.sleep(0.2)
        rpdos = monitor.rpdos()
        monitor.close()
        assert accepted >= 3 and len(rpdos) > 100
        per_drive = [[] for _ in range(4)]
        for k, _, target, _ in rpdos:
            per_drive[k].append(target)
        one_count = 1.0 / master.scaling.counts_per_radian
        for k in range(4):
            q = master.scaling.counts_to_position(np.array([[c] * 4 for c in per_drive[k]]))[:, k]
            assert np.all(q >= LIMITS.position_min - one_count[k]) and np.all(q <= LIMITS.position_max + one_count[k])
            assert np.max(np.abs(np.diff(q))) <= master.config.max_step_per_period + 2 * one_count[k]


def test_limit_clips_any_setpoint():
    rng = np.random.default_rng(3)
    with bridge(boot=False) as (master, sims):
        master.commanded = np.full(4, 0.6)
        for _ in range(2000):
            request = rng.normal(0.6, 2.0, 4)
            previous = master.commanded.copy()
            limited = master._limit(request)
            assert np.all(limited >= LIMITS.position_min) and np.all(limited <= LIMITS.position_max)
            assert np.all(np.abs(limited - previous) <= master.config.max_step_per_period + 1e-12)
            master.commanded = limited


# -- safety -------------------------------------------------------------------------------------
def quick_stop_tick(recorder, after_tick, drives=(0, 1, 2, 3)):
    """The first tick after after_tick whose RPDOs quick-stop these drives (waits for it a little)."""
    def find():
        return recorder.first_tick(lambda counts, words: all(words[k] == cia402.CW_QUICK_STOP for k in drives),
                                   after_tick)
    wait_until(lambda: find() is not None, 1.0)
    return find()


def latch(master, text):
    for tick, when, cause in list(master.fault_log):
        if text in cause:
            return tick, cause
    return None, None


def assert_recovers(master, sims):
    ok, message = master.reset_fault()
    assert ok, message
    ok, message = master.enable()
    assert ok, message
    assert enabled_states(master) and not master.faults, ([d.state.name for d in master.drives], master.faults)


def test_stale_tpdos_quick_stop_and_recovery():
    with bridge(enable=True) as (master, sims):
        recorder = RpdoRecorder(master)
        frozen_at = master._tick
        sims.freeze_tpdos(2)
        assert wait_until(lambda: master.faults, 1.0)
        tick, cause = latch(master, "no TPDO")
        assert "drive 2 (joint_1)" in cause
        n = master.config.tpdo_stale_periods
        # Counted in SYNCs sent (a stall of this process sends none), up to the bus time the receive
        # thread has handled: its lag (allowed here up to a heartbeat timeout) defers the judgement.
        deferral = round(master.config.heartbeat_timeout / master.config.sync_period)
        assert tick - frozen_at <= n + 3 + deferral
        assert quick_stop_tick(recorder, frozen_at) - tick <= 2
        assert wait_until(lambda: all(d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values() if d.node_id != 2))
        ok, message = master.reset_fault()
        assert not ok and "no TPDO" in message  # the cause is still there
        answered = master.drives[1].tpdo_count
        sims.freeze_tpdos(2, False)
        assert wait_until(lambda: master.drives[1].tpdo_count > answered + 2)  # answering again
        assert_recovers(master, sims)


def test_heartbeat_loss_quick_stop_and_recovery():
    with bridge(enable=True) as (master, sims):
        recorder = RpdoRecorder(master)
        sims.set_heartbeat(4, False)
        assert wait_until(lambda: master.faults, 1.0)
        tick, cause = latch(master, "heartbeat")
        assert cause is not None and "drive 4 (joint_3)" in cause
        assert quick_stop_tick(recorder, tick - 1) - tick <= 2
        ok, message = master.enable()
        assert not ok and "reset_fault" in message
        sims.set_heartbeat(4, True)
        time.sleep(0.05)
        assert_recovers(master, sims)


def starve_receive_thread(master, seconds):
    """The master's receive thread stops reading for `seconds`, once (frames queue up meanwhile), as
    when it waits for the CPU. Returns (event set when it reads again, [age (s) of the first frame it
    read then])."""
    receive = master.bus.recv
    resumed = threading.Event()
    pending = [seconds]
    ages = []

    def starved_recv(timeout=None):
        if not pending:
            return receive(timeout)
        time.sleep(pending.pop())
        message = receive(timeout)
        if message is not None:
            ages.append(time.time() - message.timestamp)
        resumed.set()
        return message

    master.bus.recv = starved_recv
    return resumed, ages


def heartbeat_silence_at_latch(master, node_id):
    """(s between the drive's last heartbeat received and the latch of its loss, the latch tick). As the
    master counts silence: from its boot at the earliest (heartbeats from before it are a grace)."""
    for tick, when, cause in list(master.fault_log):
        if "heartbeat" in cause and f"drive {node_id} " in cause:
            return when - max(master._by_node[node_id].last_heartbeat, master._boot_time), tick
    return None, None


def test_a_starved_receive_thread_fakes_no_heartbeat_or_tpdo_loss():
    with bridge(enable=True) as (master, sims):
        timeout = master.config.heartbeat_timeout
        stale = master.config.tpdo_stale_periods * master.config.sync_period
        seconds = 3 * timeout  # well past the heartbeat timeout and the stale-TPDO time (0.02 s)
        ticks = master._tick
        resumed, ages = starve_receive_thread(master, seconds)
        assert resumed.wait(2.0)
        assert ages and ages[0] > max(timeout, stale), ages  # the reader really fell that far behind
        time.sleep(0.1)  # it catches up (about 0.3 s of frames)
        # SYNC ran all along and the drives answered: the silence was the reader's, not the bus's.
        assert master._tick - ticks > 0.5 * seconds / master.config.sync_period
        assert not master.faults, master.faults
        assert enabled_states(master) and all(d.heartbeat_ok for d in master.drives)
        assert all(master.snapshot()["heartbeat_ok"])


def test_a_process_stall_after_the_sync_loop_woke_fakes_no_blind_receive_thread():
    """The whole bus process stopped between the SYNC loop's wake-up (where it accounts for stalls) and
    its judgement: the judgement is of the wake-up's time, the next tick counts the stop as a stall. Made
    here by holding the master's lock past RECEIVE_BLIND_LIMIT: the SYNC thread has woken and waits
    for it, the receive thread waits for it with a drive's heartbeat (as every thread of a stopped
    process waits). Before: 'receive thread has not caught up' latched after the stop (seen in CI once,
    after a SIGSTOP of the bus process)."""
    from par4_ros.drives.supervision import RECEIVE_BLIND_LIMIT

    with bridge(enable=True) as (master, sims):
        ticks = master._tick
        with master.lock:
            time.sleep(RECEIVE_BLIND_LIMIT + 0.5)
        assert wait_until(lambda: master._tick > ticks + 50, 5.0)
        assert not any("receive thread" in cause for cause in master.faults), master.faults
        assert master.stats.stalls and max(master.stats.stalls) > RECEIVE_BLIND_LIMIT  # seen as a stall


def test_a_receive_thread_that_stays_blind_latches_one_fault():
    """A receive thread starved past RECEIVE_BLIND_LIMIT: one latched cause, not a new text (with the
    blind time in it) every tick."""
    from par4_ros.drives.supervision import RECEIVE_BLIND_LIMIT

    with bridge(enable=True) as (master, sims):
        receive, release = master.bus.recv, threading.Event()

        def blind_recv(timeout=None):
            release.wait(30.0)  # reads nothing until the checks below are done
            return receive(timeout)

        master.bus.recv = blind_recv
        try:
            # (blindness counts the time this process ran: stalls of a loaded machine stretch it)
            assert wait_until(lambda: any("receive thread" in c for c in master.faults), 20.0, step=0.01)
            ticks = master._tick
            assert wait_until(lambda: master._tick > ticks + 20, 10.0)  # it stays blind for these ticks
            blind = [cause for _, _, cause in master.fault_log if "receive thread" in cause]
            assert len(blind) == 1, blind
            assert f"more than {RECEIVE_BLIND_LIMIT} s" in blind[0]
        finally:
            master.bus.recv = receive
            release.set()


class Delays:
    """What may hold a judgement up here, from now on: stalls of this process (silence then does not
    count: the drives simulated here stall with it), the latest a SYNC tick went out (a late tick
    judges late) and how far the receive thread was behind the clock when a fault latched (it waits
    for a CPU like any thread on this shared machine)."""

    def __init__(self, master):
        self.master = master
        self.stalls, self.ticks = len(master.stats.stalls), len(master.stats.lateness)
        self.receive_lag = 0.0
        latch = master._latch

        def latch_noting_the_lag(cause):
            self.receive_lag = max(self.receive_lag, master.clock() - master._rx_horizon)
            latch(cause)
        master._latch = latch_noting_the_lag

    def total(self):
        stats = self.master.stats
        lateness = list(stats.lateness)[self.ticks:]
        return sum(list(stats.stalls)[self.stalls:]) + max(lateness, default=0.0) + self.receive_lag


def record_judgements(master):
    """[(tick, clock, receive horizon)] of every safety judgement of the SYNC loop from now on."""
    judgements = []
    present = master._present_causes

    def noting(now, for_reset=False):
        if not for_reset:
            judgements.append((master._tick, now, master._rx_horizon))
        return present(now, for_reset)
    master._present_causes = noting
    return judgements


# The wall-clock bound leaves out some scheduling delay of a loaded 2-core VM: retried. The first
# judgement that can see the silence latching it is checked on the master's own record, not timed.
@pytest.mark.flaky(reruns=2)
def test_heartbeat_loss_is_found_within_the_timeout_and_two_sync_periods():
    with bridge(enable=True) as (master, sims):
        delays = Delays(master)
        judgements = record_judgements(master)
        sims.set_heartbeat(4, False)
        assert wait_until(lambda: heartbeat_silence_at_latch(master, 4)[0] is not None, 1.0)
        silence, tick = heartbeat_silence_at_latch(master, 4)
        timeout, period = master.config.heartbeat_timeout, master.config.sync_period
        last = max(master._by_node[4].last_heartbeat, master._boot_time)
        assert silence > timeout  # never before the timeout
        # Latched by the first judgement whose receive horizon showed more than the timeout of silence.
        seen = [(t, h) for t, _, h in judgements if master._running_time(last, h) > timeout]
        assert seen and seen[0][0] == tick, (seen[:2], tick)
        assert silence <= timeout + 2 * period + delays.total(), (silence, delays.total())
        assert all("drive 4 " in cause for cause in master.faults), master.faults


def test_a_heartbeat_lost_while_the_receive_thread_is_starved_is_found_when_it_catches_up():
    with bridge(enable=True) as (master, sims):
        resumed, _ = starve_receive_thread(master, 3 * master.config.heartbeat_timeout)
        time.sleep(0.02)  # the reader is asleep now
        sims.set_heartbeat(4, False)
        assert resumed.wait(2.0)
        assert wait_until(lambda: master.faults, 1.0)
        assert heartbeat_silence_at_latch(master, 4)[0] is not None, master.faults
        assert all("drive 4 " in cause for cause in master.faults), master.faults


# The bound leaves out some scheduling delay of a loaded 2-core VM (~1 run in 20): retried, as the e2e tests are.
@pytest.mark.flaky(reruns=2)
def test_a_silent_bus_is_found_within_the_bounds():
    # Every drive silent at once: no frame arrives, the receive horizon moves on with the idle waits.
    with bridge(enable=True) as (master, sims):
        delays = Delays(master)
        frozen_at = master._tick
        for node_id in master.config.node_ids:
            sims.freeze_tpdos(node_id)
            sims.set_heartbeat(node_id, False)
        assert wait_until(lambda: all(heartbeat_silence_at_latch(master, n)[0] is not None
                                      for n in master.config.node_ids), 1.0), master.faults
        n, period, timeout = master.config.tpdo_stale_periods, master.config.sync_period, master.config.heartbeat_timeout
        for drive in master.drives:
            tick, cause = latch(master, f"drive {drive.node_id} ({drive.joint_name}): no TPDO")
            assert cause is not None, master.faults
            assert tick - frozen_at <= n + 4, (tick, frozen_at)  # SYNCs sent: stalls add none
            silence, _ = heartbeat_silence_at_latch(master, drive.node_id)
            # + half a period: on a silent bus the horizon moves on at the end of each receive wait
            assert timeout < silence <= timeout + 2.5 * period + delays.total(), (silence, delays.total())


def test_emcy_quick_stops_all_drives_and_recovers():
    with bridge(enable=True) as (master, sims):
        recorder = RpdoRecorder(master)
        stalls = len(master.stats.stalls)
        injected_at = master._tick
        sims.inject_fault(3, 0x7305)
        assert wait_until(lambda: master.faults, 1.0)
        tick, cause = latch(master, "EMCY")
        assert "drive 3 (joint_2)" in cause and "incremental sensor" in cause and "0x7305" in cause
        stop = quick_stop_tick(recorder, injected_at, drives=(0, 1, 3))
        assert stop - injected_at <= 2 or len(master.stats.stalls) > stalls
        assert stop - tick <= 2
        assert master.drives[2].last_emcy_code == 0x7305
        assert wait_until(lambda: sims.drives[3].state == State.FAULT and all(
            d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values() if d.node_id != 3))
        assert_recovers(master, sims)  # fault reset edge clears the drive's fault


def test_following_error_quick_stop():
    with bridge(enable=True) as (master, sims):
        recorder = RpdoRecorder(master)
        sims.drives[1].motor.torque_limit = 0.1  # cannot hold the arm against gravity: it sags
        assert wait_until(lambda: master.faults, 2.0)
        tick, cause = latch(master, "following error")
        assert cause is not None and "drive 1 (joint_0)" in cause, list(master.fault_log)
        assert quick_stop_tick(recorder, tick - 1, drives=(1, 2, 3)) - tick <= 2
        sims.drives[1].motor.torque_limit = 70.0
        assert_recovers(master, sims)


def test_late_receive_thread_pairs_each_tpdo_with_the_sync_it_answers():
    # The receive thread gets to every frame 8 ms (4 SYNC periods) after it arrived, as when it waits
    # for the GIL. Each TPDO must still be compared with the target of the SYNC it answers: paired with
    # the tick current when it is processed, a fast move shows 4 periods of travel (~0.09 rad here) as
    # following error and quick-stops drives that track well.
    with bridge(enable=True) as (master, sims):
        receive = master.bus.recv

        def late_recv(timeout=None):
            message = receive(timeout)
            if message is not None:
                time.sleep(max(0.0, message.timestamp + 0.008 - time.time()))
            return message

        master.bus.recv = late_recv
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.6, -0.6, 0.6, -0.6], 0.1)
        start = time.monotonic() + 0.03
        code, message = master.submit_trajectory(t, p, v, a, start_time=start)
        assert code == Code.SUCCESS, message
        worst = 0.0
        while time.monotonic() < start + 0.2 and not master.faults:
            with master.lock:
                worst = max(worst, max(abs(d.following_error) for d in master.drives))
            time.sleep(0.001)
        assert not master.faults, master.faults
        assert wait_until(lambda: np.allclose([sim_position(d) for d in sims.drives.values()], p[-1], atol=1e-3), 2.0)
        assert not master.faults and enabled_states(master)
        assert worst < 0.02, worst  # the real tracking error of these drives on this move is a few mrad
        master.bus.recv = receive


def test_failed_send_quick_stop_and_recovery():
    with bridge(enable=True) as (master, sims):
        recorder = RpdoRecorder(master)
        before = master._tick
        master.bus.fail_sends(1)
        assert wait_until(lambda: master.faults, 1.0)
        tick, cause = latch(master, "send failed")
        assert cause is not None and "injected send failure" in cause
        assert quick_stop_tick(recorder, before) - tick <= 2
        assert master.stats.send_failures == 1
        assert_recovers(master, sims)


def test_halt_and_re_enable():
    with bridge(enable=True) as (master, sims):
        ok, _ = master.halt()
        assert ok and wait_until(lambda: all(d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values()))
        assert not master.faults
        ok, message = master.enable()
        assert ok, message
        master.disable()
        assert wait_until(lambda: all(d.state == State.SWITCH_ON_DISABLED for d in sims.drives.values()))


def test_ten_thousand_random_frames_are_counted_and_ignored():
    rng = np.random.default_rng(11)
    with bridge(enable=False, tpdo_stale_periods=50, heartbeat_timeout=0.5) as (master, sims):
        ids = master.config.node_ids
        # Frames the drives act on (NMT, SYNC, their RPDOs and SDO requests) would command them; every
        # other id is fair game. Ids the master consumes get wrong lengths: malformed, not plausible.
        avoid = {0x000, 0x080} | {0x200 + n for n in ids} | {0x600 + n for n in ids}
        consumed = {base + n: size for n in ids for base, size in ((0x180, 8), (0x280, 5), (0x700, 1), (0x080, 8), (0x580, 8))}
        rogue = FastVirtualBus(channel=master.config.channel)
        before_unknown, before_malformed = master.stats.unknown_frames, master.stats.malformed_frames
        sent = 0
        while sent < 10_000:
            cob_id = int(rng.integers(1, 0x800))
            if cob_id in avoid:
                continue
            length = int(rng.integers(0, 9))
            if cob_id in consumed and length == consumed[cob_id]:
                length = (length + 1) % 9
            rogue.send(can.Message(arbitration_id=cob_id, data=rng.integers(0, 256, length).astype(np.uint8).tobytes(),
                                   is_extended_id=False))
            sent += 1
        rogue.shutdown()
        counted = lambda: (master.stats.unknown_frames - before_unknown) + (master.stats.malformed_frames - before_malformed)  # noqa: E731
        assert wait_until(lambda: counted() >= sent, 5.0), counted()
        assert counted() == sent
        assert master.stats.malformed_frames - before_malformed > 50  # about 20 of 2040 ids are consumed ones
        # Still working: the master's threads run, the drives answer, and they can be enabled.
        assert master._rx_thread.is_alive() and master._sync_thread.is_alive()
        if master.faults:
            master.reset_fault()
        ok, message = master.enable()
        assert ok, message


def test_full_feedforward_puts_the_dynamic_model_torque_in_the_rpdos():
    with bridge(enable=True, feedforward="full") as (master, sims):
        monitor = BusMonitor(master.config.channel, master.config.node_ids)
        q0 = master.commanded.copy()
        t, p, v, a = quintic_move(q0, [0.3, 0.2, 0.25, 0.1], 0.2)
        start = time.monotonic() + 0.01
        code, message = master.submit_trajectory(t, p, v, a, start_time=start)
        assert code == Code.SUCCESS, message
        trajectory = master.player.expected_at(time.monotonic() + 0.05)
        assert trajectory.torques is not None and trajectory.torques.shape == p.shape
        assert wait_until(lambda: time.monotonic() > start + 0.3 + master.stats.playback_delay, 2.0)
        offsets = np.zeros((0, 4))
        rpdos = monitor.rpdos()
        monitor.close()
        for joint in range(4):
            offsets = np.array([[o] * 4 for k, _, _, o in rpdos if k == joint])
            on_bus = np.max(np.abs(master.scaling.permille_to_torque(offsets)[:, joint]))
            planned = np.max(np.abs(trajectory.torques[:, joint]))
            assert planned > 1.0 and abs(on_bus - planned) < 0.1 * planned, (joint, on_bus, planned)


def test_a_fault_reset_without_a_fault_leaves_the_drives_enabled_and_the_stream_playing():
    """CiA 402: a fault reset outside FAULT does nothing; reset_fault on a healthy robot left it disabled
    ("faults cleared; call enable"), a playing trajectory cut off (FUZZ14). Then a real fault still resets."""
    with bridge(enable=True) as (master, sims):
        now = master.clock()
        q0 = master.commanded.copy()
        times = np.linspace(0.0, 0.4, 41)
        positions = q0 + np.outer(np.sin(np.pi * times / 0.4) ** 2, [0.02, -0.02, 0.02, -0.02])
        code, message = master.submit_trajectory(times, positions, start_time=now + 0.05)
        assert code == Code.SUCCESS, message
        ok, message = master.reset_fault()
        assert ok and "no fault to reset" in message, message
        assert master.mode == Mode.ENABLED and master.player.continuing(master.clock())
        assert wait_until(lambda: not master.player.continuing(master.clock()), 2.0)
        assert enabled_states(master) and not master.faults, [d.state.name for d in master.drives]
        master.fault("test: a latched fault")
        assert master.mode == Mode.QUICK_STOP
        assert_recovers(master, sims)


def test_a_fault_reset_with_an_emergency_not_yet_latched_resets():
    """An EMCY received after the last tick (0x8130 from a drive whose 0x6007 reaction leaves it
    SWITCH_ON_DISABLED, not FAULT) is a fault to reset, not "no fault to reset" (review REV3)."""
    from par4_ros.drives import emcy

    with bridge(enable=True) as (master, sims):
        with master.lock:
            master._emcy_pending.append(emcy.decode(1, bytes([0x30, 0x81, 0x11, 0, 0, 0, 0, 0])))
        ok, message = master.reset_fault()
        assert ok and "no fault to reset" not in message and "faults cleared" in message, message
        assert not master._emcy_pending and master.mode == Mode.DISABLED
