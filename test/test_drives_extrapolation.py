"""What a drive gets on a missed SYNC period (issue 14): the simulated CSP drive, off lock-step,
continues the last targets' motion (extrapolation_time) and the master's stream follows the bus clock,
so the arm never holds mid-motion; lock-step drives (tests, make run) pause with the plan as before.

The drive-level cases feed one SimulatedDrive SYNCs at chosen times on its own clock (no bus, no
threads): deterministic, nothing timed. The arm is read from the drive's own loop samples."""
import math

import numpy as np
import pytest
from drives_fixtures import MODEL, bridge, quintic_move, wait_until

from par4_ros.codes import Code
from par4_ros.drives import cia402, factory, sim_drive
from par4_ros.drives.cia402 import State
from par4_ros.drives.units import JointScaling

PERIOD = 0.002
PARAMS = factory.default_parameters()
SCALING = JointScaling.from_parameters(PARAMS["drives"])
MOTOR = factory.motor_models(PARAMS["sim"], None)[0][0]
QUICK_STOP = 500.0  # rad/s^2, as the master writes 0x6085 (can.yaml quick_stop_deceleration)


def sinusoid(t):
    """A joint moving 0.5 rad at 1.5 Hz: 4.7 rad/s, 44 rad/s^2 peak (position, velocity, acceleration)."""
    w = 2 * math.pi * 1.5
    return 0.6 + 0.5 * math.sin(w * t), 0.5 * w * math.cos(w * t), -0.5 * w * w * math.sin(w * t)


def enabled_drive(extrapolation_time, lockstep=False, start=sinusoid):
    drive = sim_drive.SimulatedDrive(1, SCALING.joint(0), MOTOR, 0.6)
    drive.lockstep = lockstep
    drive.extrapolation_time = extrapolation_time
    drive.nmt_state = sim_drive.NMT_OPERATIONAL
    drive.state = State.OPERATION_ENABLED
    # What the master writes at boot: the interpolation period (2 ms) and the quick stop deceleration.
    drive._od_cache[(cia402.INTERPOLATION_PERIOD, 1)] = round(PERIOD * 1000)  # noqa: SLF001
    drive._od_cache[(cia402.QUICK_STOP_DECELERATION, 0)] = round(QUICK_STOP * drive._counts_per_rad)  # noqa: SLF001
    q0, v0, _ = start(0.0)
    drive.q = drive.reference = drive.segment_start = drive.segment_end = q0
    drive.qd = v0
    drive.samples, drive.sample_every = ([], []), 4  # the arm every 1 ms of the drive's clock
    return drive


def stream(drive, plan, seconds, missed=(), follow_bus_clock=True, jitter=()):
    """A master's stream to one drive: SYNC k at k * PERIOD (plus jitter[k]), its RPDO the plan's target
    two periods ahead and the feed-forward torque (actuator model) half a period before it. Missed
    SYNCs send nothing; after them the master either follows the bus clock (a fresh target for the
    SYNC that ends the gap, before it, as DriveMaster._send_catch_up) or pauses its plan clock."""
    jitter = dict(jitter)
    shift, gap = 0.0, False
    send = lambda *_: None  # noqa: E731
    for k in range(1, int(seconds / PERIOD) + 1):
        if k in missed:
            shift += 0.0 if follow_bus_clock else PERIOD
            gap = True
            continue
        if gap and follow_bus_clock:
            drive.pending_target = drive._counts(plan((k + 1) * PERIOD)[0])  # noqa: SLF001
        gap = False
        drive.on_sync(k * PERIOD + jitter.get(k, 0.0), send)
        when = max(0.0, (k + 2) * PERIOD - shift)
        q, qd, qdd = plan(when - PERIOD / 2)
        torque = MOTOR.inertia * qdd + MOTOR.viscous_friction * qd - MOTOR.gravity_torque * math.cos(q)
        drive.pending_target = drive._counts(plan(when)[0])  # noqa: SLF001
        drive.pending_torque_offset = round(1000 * torque / drive._torque_scale)  # noqa: SLF001
    return np.array(drive.samples[0]), np.array(drive.samples[1])


def felt_acceleration(times, q, after=0.1):
    """Peak |arm acceleration| (rad/s^2) by second differences of the drive's 1 ms samples."""
    spacing = float(np.median(np.diff(times)))
    a = np.abs(np.diff(q, 2)) / spacing ** 2
    return float(np.max(a[times[1:-1] > after]))


BASELINE = felt_acceleration(*stream(enabled_drive(0.02), sinusoid, 1.0))
MISSED_RUNS = {"one period": range(300, 301), "three periods": range(300, 303),
               "six periods (12 ms, the longest stall the bench saw)": range(300, 306)}


def test_the_baseline_is_the_plan_felt_through_the_drives_interpolation():
    assert 44.0 < BASELINE < 1.15 * 44.5, BASELINE


@pytest.mark.parametrize("missed", MISSED_RUNS.values(), ids=MISSED_RUNS.keys())
def test_missed_periods_mid_motion_are_bridged_without_a_jolt(missed):
    """At 4.7 rad/s the SYNCs stop for 1 to 6 periods: the drive goes on with the last targets' motion,
    the master's next target is where the drive already is, the arm feels what it feels without a miss."""
    drive = enabled_drive(0.02)
    felt = felt_acceleration(*stream(drive, sinusoid, 1.0, missed=set(missed)))
    assert felt <= 1.1 * BASELINE, (felt, BASELINE)
    assert drive.extrapolated_periods == len(missed)


@pytest.mark.parametrize("missed", MISSED_RUNS.values(), ids=MISSED_RUNS.keys())
def test_the_hold_of_a_drive_that_does_not_extrapolate_is_what_the_bound_catches(missed):
    """The behaviour before: the drive holds after half a period and the stream pauses, so the arm stops
    and restarts: many times the plan's acceleration (what the bench's 169 m/s^2 was)."""
    felt = felt_acceleration(*stream(enabled_drive(0.0), sinusoid, 1.0, missed=set(missed), follow_bus_clock=False))
    assert felt > 5 * BASELINE, (felt, BASELINE)


def test_sync_jitter_moves_the_drives_slot_grid_only_slowly():
    """SYNCs late by up to 0.3 ms at random: the drive's segments stay on its own slot grid (a drive
    synchronised to SYNC), the arm feels little more than without jitter (starting each segment at the
    SYNC's arrival, as without extrapolation, it felt about three times the plan)."""
    rng = np.random.default_rng(3)
    jitter = {k: float(rng.uniform(0.0, 0.0003)) for k in range(1, 501)}
    felt = felt_acceleration(*stream(enabled_drive(0.02), sinusoid, 1.0, jitter=jitter))
    assert felt <= 1.1 * BASELINE, (felt, BASELINE)
    held = felt_acceleration(*stream(enabled_drive(0.0), sinusoid, 1.0, jitter=jitter))
    assert held > 2 * BASELINE, held


def stopping(t):
    """From 3 rad/s to rest at t = 0.5 s at constant deceleration (6 rad/s^2), then at rest."""
    t = min(t, 0.5)
    return 0.6 + 3.0 * t - 3.0 * t * t, 3.0 - 6.0 * t, -6.0 if t < 0.5 else 0.0


def test_a_missed_stretch_at_the_end_of_a_move_costs_next_to_nothing():
    """The SYNCs stop 6 ms before the plan reaches rest and stay away 16 ms: the extrapolation runs on
    through rest (it cannot tell a stop from a joint reversing mid-motion, which a Par4's joints do), by
    no more than the plan's deceleration over the gap, and the arm settles at the end."""
    drive = enabled_drive(0.02, start=stopping)
    times, q = stream(drive, stopping, 0.8, missed=set(range(247, 255)))
    end = stopping(1.0)[0]
    gap = 0.016
    assert np.max(np.abs(q[times > 0.49] - end)) < 0.5 * 6.0 * gap ** 2 + 1e-4, np.max(np.abs(q[times > 0.49] - end))
    assert abs(q[-1] - end) < 1e-4 and drive.extrapolated_periods == 8


def reversing(t):
    """A joint that reverses mid-motion (as the Par4's do while the tool moves on): from 3 rad/s at
    -15 rad/s^2, through rest at t = 0.2 s."""
    return 0.6 + 3.0 * t - 7.5 * t * t, 3.0 - 15.0 * t, -15.0


def test_a_joint_reversing_during_missed_periods_is_bridged_too():
    """Missed periods right where the joint's speed goes through zero: the extrapolation goes through it
    with the plan (stopping at rest instead felt several times the plan's acceleration)."""
    baseline = felt_acceleration(*stream(enabled_drive(0.02, start=reversing), reversing, 0.4), after=0.1)
    drive = enabled_drive(0.02, start=reversing)
    felt = felt_acceleration(*stream(drive, reversing, 0.4, missed=set(range(98, 102))), after=0.1)
    assert 14.0 < baseline < 16.5 and felt <= 1.2 * baseline, (felt, baseline)


def constant_speed(t):
    return 0.3 + 2.0 * t, 2.0, 0.0


def test_beyond_its_extrapolation_the_drive_ramps_down_instead_of_holding():
    """At 2 rad/s the SYNCs stop for 80 ms (the extrapolation covers 20 ms): the arm goes on, then slows
    down on the quick stop deceleration to rest, never stopping harder than that ramp."""
    drive = enabled_drive(0.02, start=constant_speed)
    last = 200
    times, q = stream(drive, constant_speed, last * PERIOD)
    drive.on_sync(last * PERIOD + 0.08, lambda *_: None)
    times, q = np.array(drive.samples[0]), np.array(drive.samples[1])
    gap = times > last * PERIOD
    speed = np.diff(q[gap]) / np.diff(times[gap])
    assert speed[0] > 1.9 and abs(speed[-1]) < 0.05, (speed[0], speed[-1])  # moving on, then at rest
    t_gap = times[gap][1:] - last * PERIOD
    assert np.all(speed[t_gap < 0.02] > 1.9)  # the extrapolation: on at speed
    deceleration = -np.diff(speed) / np.diff(times[gap])[1:]
    assert np.max(deceleration) < 1.3 * QUICK_STOP, np.max(deceleration)


# SYNC arrivals, in periods since the last one, that an in-process master's SYNC thread made when the
# interpreter was busy right after enable (adept_plan, gc.collect): late by 1 to 8 periods again and again.
LATE_SYNCS = [3, 1, 1, 3, 1, 2, 6, 1, 4, 1, 2, 1, 4, 2, 3, 1, 2, 2, 1, 5, 1, 2, 1, 1, 9, 5, 7, 1, 2, 2, 4, 1, 1, 2, 4, 2]


def holding(drive, period, gaps, first_step_counts, jitter=0.0):
    """A drive just enabled at rest (0.6 rad) gets a held target, the first one `first_step_counts` off
    the arm (the enabling targets follow the arm: a count of rounding or of its sag), with the gravity
    feed-forward; SYNCs `gaps` periods apart (every other one `jitter` periods late). The master pauses
    its plan over missed periods (nothing plays): every target is the same. The arm's and the
    reference's largest distance from the held target."""
    drive._od_cache[(cia402.INTERPOLATION_PERIOD, 1)] = round(period * 1000)  # noqa: SLF001
    held = drive._counts(0.6)  # noqa: SLF001
    target = drive._direction * (held - drive._zero) / drive._counts_per_rad  # noqa: SLF001
    torque = round(-1000 * MOTOR.gravity_torque * math.cos(0.6) / drive._torque_scale)  # noqa: SLF001
    t, worst = 0.0, 0.0
    for k, gap in enumerate(gaps):
        t += (gap + (jitter if k % 2 else 0.0)) * period
        drive.on_sync(t, lambda *_: None)
        drive.pending_target = held - (first_step_counts if k == 0 else 0)
        drive.pending_torque_offset = torque
        worst = max(worst, abs(drive.q - target), abs(drive.reference - target))
    return worst


@pytest.mark.parametrize("period", [0.001, 0.002])
@pytest.mark.parametrize("first_step_counts", [1, 5])
def test_a_held_target_stays_held_through_syncs_that_come_late_again_and_again(period, first_step_counts):
    """After a target step of a count or a few, late SYNCs: the drive must hold (what a drive at rest
    extrapolates is rest). The speed it derived after each gap once held the extrapolation's own miss
    (new target minus where it took the targets), so the next gap extrapolated that, and missed by
    more: here the arm went 1e23 rad off; in an in-process stream the master latched following errors
    of 0.07-0.4 rad on all four drives, holding, before any trajectory. Held, the arm stays within
    tens of micro-radians (the loop's static error under the feed-forward's rounding, the first step)."""
    drive = enabled_drive(0.02, start=lambda t: (0.6, 0.0, 0.0))
    worst = holding(drive, period, [1, 1] + LATE_SYNCS * 3, first_step_counts)
    assert worst < 2e-4, worst
    assert drive.extrapolated_periods == 3 * sum(gap - 1 for gap in LATE_SYNCS)


@pytest.mark.parametrize("gap", [5, 7, 9, 15])
def test_a_held_target_stays_held_when_every_sync_is_late_by_many_periods(gap):
    """Every SYNC `gap` periods after the last (within the 20 ms extrapolation), each other one 0.3 of a
    period later still (its segment starts off the reference): the segment's correction of the
    reference must end with the segment. Extrapolated over a gap of n periods, it moved the reference
    by about n / 2 times the offset it corrects, so the offset grew by n / 2 - 1 times per gap (10^8 rad
    after 60 gaps of 5, even with the targets' speed derived from the targets alone)."""
    drive = enabled_drive(0.02, start=lambda t: (0.6, 0.0, 0.0))
    worst = holding(drive, 0.001, [1, 1] + [gap] * 60, 5, jitter=0.3)
    assert worst < 1e-3, worst


def test_lockstep_drives_are_untouched_by_the_extrapolation_setting():
    """Lock-step physics (tests, make run) never misses a SYNC (a stall pauses the robot): the setting
    changes nothing there, jitter and missing SYNCs included."""
    rng = np.random.default_rng(5)
    jitter = {k: float(rng.uniform(0.0, 0.0005)) for k in range(1, 251)}
    drives = [enabled_drive(window, lockstep=True) for window in (0.0, 0.02)]
    for drive in drives:
        stream(drive, sinusoid, 0.5, missed={100, 101, 102}, follow_bus_clock=False, jitter=jitter)
    assert drives[0].q == drives[1].q and drives[0].qd == drives[1].qd
    assert drives[0].samples == drives[1].samples
    assert drives[0].extrapolated_periods == drives[1].extrapolated_periods == 0


def test_factory_extrapolates_only_off_lockstep():
    params = factory.default_parameters()
    assert params["sim"]["lockstep"] is True and params["extrapolation_time"] == 0.0  # a drive not checked holds
    params["extrapolation_time"] = 0.02
    master, sims, _ = factory.build(params, MODEL)
    assert master.extrapolation_periods == 0
    assert all(d.extrapolation_time == 0.0 for d in sims.drives.values())
    params["sim"] = dict(params["sim"], lockstep=False)
    master, sims, _ = factory.build(params, MODEL)
    assert master.extrapolation_periods == int(params["extrapolation_time"] / params["sync_period"] + 1e-9) > 0
    assert all(d.extrapolation_time == params["extrapolation_time"] for d in sims.drives.values())


def _moving(master):
    t, p, v, a = quintic_move(master.commanded.copy(), [0.3, -0.2, 0.25, -0.15], 2.0)
    code, message = master.submit_trajectory(t, p, v, a)
    assert code == Code.SUCCESS, message
    return t, p, v, a


def test_the_stream_follows_the_bus_clock_through_periods_the_drives_bridge():
    with bridge(enable=True, sim_lockstep=False, extrapolation_time=0.02) as (master, _):
        _moving(master)
        with master.lock:  # (the SYNC thread waits meanwhile: only this call changes anything)
            delay, paused, bridged = (master.player.stream_delay, master.stats.playback_delay,
                                      master.stats.extrapolated_periods)
            assert master._missed(3, master.clock()) is True  # noqa: SLF001
            assert (master.player.stream_delay, master.stats.playback_delay) == (delay, paused)
            assert master.stats.extrapolated_periods == bridged + 3
            assert not master.faults
            # beyond the drives' 10 periods, mid-motion: quick stop, said
            assert master._missed(11, master.clock()) is False  # noqa: SLF001
        assert any("beyond the drives' extrapolation" in cause for cause in master.faults), master.faults


def test_idle_or_lockstep_the_stream_pauses_as_before():
    with bridge(enable=True, sim_lockstep=False, extrapolation_time=0.02) as (master, _):
        with master.lock:  # nothing plays: pausing costs nothing, and keeps a planner's plan clock
            paused = master.stats.playback_delay
            assert master._missed(3, master.clock()) is False  # noqa: SLF001
            assert master.stats.playback_delay - paused == pytest.approx(3 * master.config.sync_period)
    with bridge(enable=True) as (master, _):  # lock-step drives: the plan pauses with them
        _moving(master)
        with master.lock:
            delay = master.player.stream_delay
            assert master._missed(3, master.clock()) is False  # noqa: SLF001
            assert master.player.stream_delay - delay == pytest.approx(3 * master.config.sync_period)
        assert not master.faults


def test_after_bridged_periods_the_drives_get_a_fresh_target_before_the_sync():
    """The RPDOs waiting in the drives were sent for the first missed SYNC: the catch-up replaces them
    with the targets for the SYNC about to go out (through the same limits, the step spanning the gap)."""
    with bridge(enable=True, sim_lockstep=False, extrapolation_time=0.02) as (master, sims):
        t, p, v, a = _moving(master)
        assert wait_until(lambda: master.player.active_at(master.clock()) is not None)
        master.stop_sync()  # (no SYNC of the loop in between: the drives' pending targets stay ours to read)
        trajectory = master.player.active_at(master.clock())
        when = trajectory.start_time + 1.0  # mid-move, far from the last target sent
        with master.lock:
            master._step_periods = 1 + 10  # noqa: SLF001 - as _missed sets it for 10 bridged periods
        master._send_catch_up(when)  # noqa: SLF001
        expected = master.scaling.position_to_counts(trajectory.evaluate(1.0)[0])
        assert sims.drain()  # (off lock-step the drives' own thread takes the RPDOs)
        pending = [sims.drives[node].pending_target for node in master.config.node_ids]
        assert pending == expected.tolist() or np.allclose(pending, expected, atol=1), (pending, expected)


def test_a_sync_late_by_most_of_a_period_is_still_its_own_slot():
    """The master counts a SYNC as missed only when it is a whole period late: one 1.2 ms or 1.7 ms late
    (no period missed) carries the next target in sequence, and the drive takes it as such."""
    for late in (0.0012, 0.0017):
        drive = enabled_drive(0.02)
        felt = felt_acceleration(*stream(drive, sinusoid, 1.0, jitter={300: late, 600: late}))
        assert felt <= 1.1 * BASELINE, (late, felt, BASELINE)
        assert drive.extrapolated_periods == 0
