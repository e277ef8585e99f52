"""SYNC sent by a periodic task (can.yaml sync_source: kernel, kernel_sync.py; issue 14): on the virtual
bus python-can's cyclic thread stands in for SocketCAN's broadcast manager (there is no SocketCAN here:
the CAN_BCM path itself is not exercised). What is checked: the SYNCs come from the task at the period
and none from the master; TPDOs are paired with the SYNC they answer; the records go ahead of the
drives; a stall of the master's refill loop within the lead costs the arms nothing while SYNC goes on;
stopping the master (or its refill loop) stops the task; SYNCs that stop coming mid-motion quick-stop;
the parameter validation."""
import time

import can
import numpy as np
import pytest
from drives_fixtures import MODEL, bridge, quintic_move, wait_until

from par4_ros.codes import Code
from par4_ros.config import ConfigError
from par4_ros.drives import factory
from par4_ros.drives.cia402 import State
from par4_ros.drives.master import BridgeConfig
from par4_ros.drives.streaming import SYNC_COB_ID
from par4_ros.drives.virtual_bus import FastVirtualBus

# the longest lead and 50 ms of extrapolation, as test_drives_ip_buffer.py's BUFFERED (a niced test
# process on a loaded machine stalls for 20 ms at times)
KERNEL = dict(drive_mode="ip_buffered", sim_lockstep=False, extrapolation_time=0.05, ip_buffer_lead=0.04,
              sync_source="kernel")


# Moves on the simulated drives' wall clock: a stall of this machine beyond the buffers (100 ms happen
# under load) quick-stops them, rightly; a rerun still fails on a real defect.
WALL_CLOCK = pytest.mark.flaky(reruns=2)


class SyncListener:
    """A passive node on the channel: the time (wall clock, python-can's stamp) of every SYNC on the bus."""

    def __init__(self, channel):
        self.bus = FastVirtualBus(channel=channel)

    def syncs(self):
        times = []
        while (message := self.bus.recv(timeout=0)) is not None:
            if message.arbitration_id == SYNC_COB_ID:
                times.append(message.timestamp)
        return times

    def close(self):
        self.bus.shutdown()


class SentByMaster:
    """Counts the SYNC frames the master's own bus handle sends."""

    def __init__(self, master):
        self.syncs = 0
        send, send_frame = master.bus.send, master.bus.send_frame

        def counting(message, timeout=None):
            if message.arbitration_id == SYNC_COB_ID:
                self.syncs += 1
            return send(message, timeout)

        def counting_frame(cob_id, data):  # (the virtual bus's frames without a can.Message)
            if cob_id == SYNC_COB_ID:
                self.syncs += 1
            return send_frame(cob_id, data)
        master.bus.send, master.bus.send_frame = counting, counting_frame


def skip_if_this_process_stalled_beyond_the_buffers(master, since: int) -> None:
    """A stall of this whole process (master and drives' thread) longer than the drives' buffer and
    extrapolation quick-stops them, rightly: the machine's (two busy loops beside this test: 146-306 ms
    here), not what the test is about. Said with the stall; any other failure stays a failure. (In CI
    such stalls were this process's own full collections, 186-228 ms: conftest keeps the earlier
    modules' objects out of them now.)"""
    stalls = list(master.stats.stalls)[since:]
    bound = master.buffer_lead_periods * master.config.sync_period + master.config.extrapolation_time
    if stalls and max(stalls) > bound:
        pytest.skip(f"machine load: this process stalled {1e3 * max(stalls):.0f} ms, beyond the drives' buffer and "
                    f"extrapolation ({1e3 * bound:.0f} ms): they quick-stopped, as they must")


def _drives(master, sims):
    return [sims.drives[node] for node in master.config.node_ids]


def _move(master, duration):
    t, p, v, a = quintic_move(master.commanded.copy(), [0.4, -0.3, 0.35, -0.3], duration)
    code, message = master.submit_trajectory(t, p, v, a)
    assert code == Code.SUCCESS, message
    return p[-1]


def test_sync_source_is_validated_in_one_line():
    params = factory.default_parameters()
    assert params["sync_source"] == "master"  # today's SYNC thread unless asked
    assert BridgeConfig.from_parameters(dict(params, sync_source="kernel", drive_mode="ip_buffered")).sync_source == "kernel"
    for overrides, wording in (({"sync_source": "bcm"}, "sync_source: expected one of master, kernel, got 'bcm'"),
                               ({"sync_source": "kernel"}, "sync_source: kernel needs drive_mode: ip_buffered (in csp"),
                               ({"sync_source": "kernel", "drive_mode": "ip_buffered", "simulate": False,
                                 "interface": "pcan"}, "needs interface socketcan")):
        with pytest.raises(ConfigError) as error:
            BridgeConfig.from_parameters(dict(params, **overrides))
        assert wording in str(error.value) and "\n" not in str(error.value), str(error.value)


@WALL_CLOCK
def test_syncs_come_from_the_periodic_task_at_the_period_and_none_from_the_master(capfd):
    with bridge(enable=False, boot=False, **KERNEL) as (master, _):
        sent = SentByMaster(master)
        listener = SyncListener(master.config.channel)
        try:
            master.boot()
            ok, message = master.enable()
            assert ok, message
            listener.syncs()
            time.sleep(0.4)
            times = listener.syncs()
        finally:
            listener.close()
        period = master.config.sync_period
        assert len(times) > 50, len(times)
        assert abs(np.median(np.diff(times)) - period) < 0.1 * period, np.median(np.diff(times))
        assert sent.syncs == 0  # the master's own handle sends none
        assert "cyclic thread" in master.sync_sender and "no immunity" in master.sync_sender
        assert any("SYNC every 2 ms sent by python-can's cyclic thread" in text for _, text in master.events)
        assert not master.faults
    # ... and said on stderr (the node's output), as the README's set-up check has it: an event alone
    # was seen only as the bus status's last_event, until the next event replaced it
    lines = [line for line in capfd.readouterr().err.splitlines() if "SYNC every 2 ms sent by" in line]
    assert len(lines) == 1 and "python-can's cyclic thread" in lines[0], lines


@WALL_CLOCK
def test_tpdos_are_paired_with_the_sync_they_answer():
    """Mid-motion (6 mrad between SYNCs), every measurement the master assembled from TPDOs holds the
    arm positions the drives had at the SYNC whose time it carries (the drives' own record at each SYNC)."""
    with bridge(enable=True, **KERNEL) as (master, sims):
        _move(master, duration=0.6)
        assert wait_until(lambda: master.player.active_at(master.clock()) is not None)
        with master.lock:
            tick = master._tick  # noqa: SLF001
        sims.record_arms(True)
        time.sleep(0.3)
        times, _, arms = sims.arm_trace()
        sims.record_arms(False)
        measurements, _ = master.measurements_since(tick, due=0.0)
        times, arms = np.array(times), np.array(arms)
        measurements = [m for m in measurements if times[0] + 0.001 < m.time < times[-1] - 0.001]
        assert len(measurements) > 50, len(measurements)
        # The drives' record has one entry per SYNC, as the master one tick: a constant offset, found by
        # time (a drive preempted between the SYNC's send and its answer on this machine measures a little
        # late, so only most of them are nearest by time), then every measurement checked at it.
        offsets = [int(np.argmin(np.abs(times - m.time))) - m.tick for m in measurements]
        offset = max(set(offsets), key=offsets.count)
        assert offsets.count(offset) > 0.8 * len(offsets), offsets
        moving = 0
        for measured in measurements:
            index = measured.tick + offset
            assert np.allclose(measured.position, arms[index], atol=1e-4), (measured.tick, measured.position,
                                                                            arms[index])
            if index + 1 < len(arms) and np.abs(arms[index + 1] - arms[index]).max() > 1e-3:
                moving += 1  # a pairing one SYNC off would fail here
        assert moving > 20, moving
        assert not master.faults


@WALL_CLOCK
def test_records_go_ahead_and_a_move_plays_through_to_its_end():
    with bridge(enable=True, **KERNEL) as (master, sims):
        lead = master.buffer_lead_periods
        assert lead == 20
        stalls_before = len(master.stats.stalls)
        end = _move(master, duration=0.5)
        assert wait_until(lambda: all(len(d.ip_buffer) >= lead for d in _drives(master, sims)))
        reached = wait_until(lambda: np.allclose([d.q for d in _drives(master, sims)], end, atol=2e-3), timeout=3.0)
        if not reached:
            skip_if_this_process_stalled_beyond_the_buffers(master, stalls_before)
        assert reached, (list(master.fault_log), master.stats.missed_periods)
        assert all(d.ip_buffer.overflows == 0 for d in _drives(master, sims))
        assert not master.faults


@WALL_CLOCK
def test_a_refill_stall_within_the_lead_costs_the_arms_nothing_and_sync_goes_on():
    """The master's lock held 12 ms mid-motion (no refill, no reception: a stall of the master): the
    periodic task sends SYNC on (the master's own SYNC would stop), the drives play their buffers, the
    refill after it sends what was missed, nothing pauses."""
    with bridge(enable=True, **KERNEL) as (master, sims):
        _move(master, duration=1.0)
        assert wait_until(lambda: master.player.active_at(master.clock()) is not None)
        time.sleep(0.2)
        drives = _drives(master, sims)
        listener = SyncListener(master.config.channel)
        try:
            with master.lock:
                missed, delay = master.stats.missed_periods, master.stats.playback_delay
                underruns = [d.underrun_periods for d in drives]
                listener.syncs()
                time.sleep(0.012)
                during = len(listener.syncs())
        finally:
            listener.close()
        assert during >= 3, during  # SYNC went on while the master stood still
        assert wait_until(lambda: master.stats.missed_periods >= missed + 3), (master.stats.missed_periods, missed)
        assert master.stats.buffered_periods >= 3 and master.stats.playback_delay == delay
        assert [d.underrun_periods for d in drives] == underruns
        assert all(d.ip_buffer.overflows == 0 for d in drives)
        assert wait_until(lambda: all(len(d.ip_buffer) >= master.buffer_lead_periods for d in drives), 3.0)
        assert not master.faults


@WALL_CLOCK
def test_a_quick_stop_keeps_sync_going_so_the_drives_take_it():
    with bridge(enable=True, **KERNEL) as (master, sims):
        _move(master, duration=1.0)
        assert wait_until(lambda: master.player.active_at(master.clock()) is not None)
        master.fault("test: quick stop")
        assert wait_until(lambda: all(d.state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)
                                      for d in master.drives), timeout=3.0), [d.state for d in master.drives]
        assert master._sync_task is not None  # noqa: SLF001


def test_closing_the_master_or_ending_its_refill_loop_stops_the_periodic_task():
    for end in ("close", "refill loop"):
        with bridge(enable=True, **KERNEL) as (master, _):
            task_bus = master._sync_task_bus  # noqa: SLF001
            thread = master._sync_task.thread  # noqa: SLF001 (python-can's cyclic thread)
            listener = SyncListener(master.config.channel)
            try:
                if end == "close":
                    master.close()
                else:
                    master._sync_stop.set()  # noqa: SLF001 (the loop ends on its own, e.g. an exception)
                    master._sync_thread.join(timeout=2.0)  # noqa: SLF001
                thread.join(timeout=1.0)
                assert not thread.is_alive() and master._sync_task is None, end  # noqa: SLF001
                listener.syncs()
                time.sleep(0.05)
                assert listener.syncs() == [], end
                with pytest.raises(can.CanOperationError):
                    task_bus.send(can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False))
            finally:
                listener.close()


@WALL_CLOCK
def test_syncs_that_stop_coming_mid_motion_quick_stop():
    with bridge(enable=True, **KERNEL) as (master, _):
        _move(master, duration=2.0)
        assert wait_until(lambda: master.player.active_at(master.clock()) is not None)
        master._sync_task.stop()  # noqa: SLF001 (as a task the kernel dropped, or a bus that stopped sending)
        assert wait_until(lambda: any("no SYNC received back" in cause for cause in master.faults)), master.faults
