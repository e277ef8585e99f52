"""The simulated drives off lock-step (physics on the wall clock) run in a thread of their own, as a
drive's processor runs beside the master: what a drive's hardware stamps must not depend on when that
thread gets to a frame. Each test holds the drives' thread (their locks) while the bus goes on, as a
busy interpreter does, then lets it catch up:

- a SYNC is taken at the instant it went on the bus (the drive's loop locks to it and samples there);
- its answers (TPDOs) carry the instant the drive would have sent them, just after that SYNC, so the
  master pairs them with that SYNC and not with a later one sent meanwhile (DriveMaster._answered_sync);
- master heartbeats that waited in the drives' queue were received in time: no heartbeat event
  (EMCY 0x8130) for a consumer time that ran out only in the thread's backlog;
- a master that really falls silent is still a heartbeat event (the check is not simply off);
- an RPDO handled late arrived when it was sent (an interpolation record counts from then);
- what the drives send reaches the bus in the order of its stamps: the master reads the bus in order
  (its receive horizon), so nothing sent now may overtake answers stamped in the past.

Lock-step drives stay inline (test_drives_tick: their frames byte for byte as before)."""
import contextlib
import struct
import threading
import time

import pytest
from drives_fixtures import MODEL, bridge_parameters

from par4_ros.drives import cia402, emcy, factory
from par4_ros.drives.boot import PDO_INVALID, RPDO_MAPPING, TPDO_MAPPINGS, TPDO_NO_RTR
from par4_ros.drives.sim_drive_set import ANSWER_DELAY
from par4_ros.drives.virtual_bus import FastVirtualBus
from test_drives_ip_buffer import sdo_write

MASTER = 127
SYNC = 0x080
HELD = 0.03  # s the drives' thread is held: 30 periods at 1 kHz, far beyond a SYNC period
RPDO_FORMAT = struct.Struct("<Hih")  # RPDO_MAPPING: controlword, target position, torque offset


@contextlib.contextmanager
def wall_clock_drives():
    """The four simulated drives as the factory builds them off lock-step, started and NMT-started,
    with a bus handle of our own standing in for the master."""
    params = bridge_parameters(sim_lockstep=False)
    _, sims, _ = factory.build(params, MODEL)
    assert not sims.inline
    probe = FastVirtualBus(channel=params["channel"])
    sims.start()
    try:
        for node_id, drive in sims.drives.items():
            with drive.lock:
                map_pdos(drive, node_id)
        probe.send_frame(0x000, bytes([0x01, 0]))  # NMT start all: TPDOs at each SYNC
        assert sims.drain()
        while probe.recv(timeout=0.0) is not None:
            pass  # boot-ups, heartbeats
        yield sims, probe
    finally:
        sims.stop()
        probe.shutdown()


def map_pdos(drive, node_id):
    """RPDO1, TPDO1 and TPDO2 as our master's boot maps them (CiA 301: invalid, mapping, valid), synchronous."""
    used = [(0x1400, 0x1600, 0x200 + node_id, RPDO_MAPPING, 0)] + [
        (0x1800 + n, 0x1A00 + n, 0x180 + 0x100 * n + node_id, entries, TPDO_NO_RTR) for n, entries in enumerate(TPDO_MAPPINGS)]
    for comm, mapping, cob_id, entries, flags in used:
        sdo_write(drive, comm, 1, PDO_INVALID | flags | cob_id)
        sdo_write(drive, mapping, 0, 0)
        for sub, (index, bits) in enumerate(entries, start=1):
            sdo_write(drive, mapping, sub, (index << 16) | bits)
        sdo_write(drive, mapping, 0, len(entries))
        sdo_write(drive, comm, 1, flags | cob_id)


@contextlib.contextmanager
def drives_held(sims):
    """Every drive's lock held: the drives' thread waits at its next frame (as behind a busy GIL)."""
    with contextlib.ExitStack() as stack:
        for drive in sims.drives.values():
            stack.enter_context(drive.lock)
        yield


def received(probe):
    frames = []
    while (message := probe.recv(timeout=0.0)) is not None:
        frames.append(message)
    return frames


def test_a_sync_handled_late_is_taken_at_the_instant_it_was_sent_and_answered_just_after_it():
    with wall_clock_drives() as (sims, probe):
        with drives_held(sims):
            first_sent, first_stamp = probe.send_frame(SYNC, b""), time.time()
            time.sleep(HELD)
            second_sent, second_stamp = probe.send_frame(SYNC, b""), time.time()
            time.sleep(HELD)
        assert sims.drain()
        for drive in sims.drives.values():
            assert drive.sync_count == 2
            assert drive.last_sync_time == pytest.approx(second_sent, abs=1e-4)  # not when the thread got to it
            assert drive.physics_time <= second_sent + 1e-3  # the loop ran up to that SYNC, not to now
        frames = received(probe)
        for node_id in sims.drives:
            for function in (0x180, 0x280):
                stamps = [m.timestamp for m in frames if m.arbitration_id == function + node_id]
                assert len(stamps) == 2, (hex(function + node_id), stamps)
                # each answer just after its own SYNC (without the stamps: both after the second one)
                assert first_stamp - 1e-4 <= stamps[0] <= first_stamp + ANSWER_DELAY + 1e-4
                assert second_stamp - 1e-4 <= stamps[1] <= second_stamp + ANSWER_DELAY + 1e-4
                assert stamps[0] < second_stamp - HELD / 2


def supervise_master(sims, consumer=0.1):
    """What our master's boot writes: 0x1016:01 = master node id << 16 | consumer ms, 0x6007 = 3."""
    for drive in sims.drives.values():
        with drive.lock:
            sdo_write(drive, 0x1016, 1, (MASTER << 16) | round(consumer * 1000))
            sdo_write(drive, 0x6007, 0, 3)


def heartbeat_events(sims, frames):
    codes = [emcy.decode(m.arbitration_id - 0x80, bytes(m.data)).code for m in frames
             if 0x81 <= m.arbitration_id <= 0xFF and len(m.data) == 8]
    return sum(drive.master_watch.events for drive in sims.drives.values()), codes


@contextlib.contextmanager
def master_heartbeats(probe, period=0.02):
    """Our master's heartbeat every `period` s from a thread of its own, for the block."""
    stop = threading.Event()

    def beat():
        while not stop.is_set():
            probe.send_frame(0x700 + MASTER, bytes([0x05]))
            stop.wait(period)
    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def test_master_heartbeats_queued_behind_a_busy_drive_thread_were_received_in_time():
    with wall_clock_drives() as (sims, probe), master_heartbeats(probe):
        supervise_master(sims, consumer=0.1)
        time.sleep(0.06)
        with drives_held(sims):
            time.sleep(0.3)  # three consumer times, heartbeats queued meanwhile
        assert sims.drain()
        time.sleep(0.05)  # the drives' timer runs again (every 10 ms) once caught up
        events, codes = heartbeat_events(sims, received(probe))
        assert events == 0 and 0x8130 not in codes, codes


def test_a_master_that_falls_silent_is_still_a_heartbeat_event():
    with wall_clock_drives() as (sims, probe):
        with master_heartbeats(probe):
            supervise_master(sims, consumer=0.1)
            time.sleep(0.06)
        frames = []
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            frames += received(probe)
            events, codes = heartbeat_events(sims, frames)
            if events == len(sims.drives) and codes.count(0x8130) == len(sims.drives):
                break
            time.sleep(0.01)
        assert events == len(sims.drives) and codes.count(0x8130) == len(sims.drives), codes


def test_an_rpdo_handled_late_arrived_when_it_was_sent():
    with wall_clock_drives() as (sims, probe):
        arrivals = {}
        for node_id, drive in sims.drives.items():
            def on_rpdo(cob_id, data, arrived=None, node_id=node_id, original=drive.on_rpdo):
                arrivals[node_id] = arrived
                return original(cob_id, data, arrived)
            drive.on_rpdo = on_rpdo
        with drives_held(sims):
            sent = {node_id: probe.send_frame(0x200 + node_id, RPDO_FORMAT.pack(0, 1000, 0)) for node_id in sims.drives}
            time.sleep(HELD)
        assert sims.drain()
        for node_id in sims.drives:
            assert arrivals[node_id] == pytest.approx(sent[node_id], abs=1e-4)  # not when the thread got to it


def test_what_the_drives_send_goes_on_the_bus_in_the_order_of_its_stamps():
    with wall_clock_drives() as (sims, probe):
        for drive in sims.drives.values():
            with drive.lock:
                sdo_write(drive, cia402.HEARTBEAT_PRODUCER_TIME, 0, 5)  # a heartbeat every 5 ms
        time.sleep(0.02)
        received(probe)
        with drives_held(sims):  # SYNCs wait for the drives' thread; their heartbeats come due meanwhile
            for _ in range(10):
                probe.send_frame(SYNC, b"")
                time.sleep(0.005)
        assert sims.drain()
        time.sleep(0.02)
        frames = received(probe)
        assert sum(1 for m in frames if 0x701 <= m.arbitration_id <= 0x77F) >= len(sims.drives)
        stamps = [m.timestamp for m in frames]
        assert stamps == sorted(stamps), [(hex(m.arbitration_id), m.timestamp) for m in frames][:20]


def test_an_answer_outside_a_sync_is_stamped_as_sent_too():
    """A master heard again after a heartbeat event: the drives clear their communication error (EMCY
    0x0000) in answer to that heartbeat, stamped just after it, so the TPDOs of a SYNC sent after it
    come after it on the bus, however late the drives' thread got to both."""
    with wall_clock_drives() as (sims, probe):
        with master_heartbeats(probe):
            supervise_master(sims, consumer=0.1)
            time.sleep(0.06)
        deadline = time.monotonic() + 2.0
        while heartbeat_events(sims, [])[0] < len(sims.drives) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.02)
        received(probe)
        with drives_held(sims):
            probe.send_frame(0x700 + MASTER, bytes([0x05]))  # heard again: EMCY 0x0000 in answer
            time.sleep(0.005)
            probe.send_frame(SYNC, b"")
            time.sleep(HELD)
        assert sims.drain()
        frames = received(probe)
        _, codes = heartbeat_events(sims, frames)
        assert codes.count(0x0000) == len(sims.drives), codes
        stamps = [m.timestamp for m in frames]
        assert stamps == sorted(stamps), [(hex(m.arbitration_id), m.timestamp) for m in frames]


def test_an_sdo_answer_handled_late_is_stamped_just_after_its_request():
    """The SDO server's answers (canopen's) are stamped as the drives' other answers: a request that
    waited HELD s for the drives' thread is answered ANSWER_DELAY after it went on the bus, not when the
    thread got to it (the master would otherwise take the bus as read up to then: its receive horizon)."""
    with wall_clock_drives() as (sims, probe):
        received(probe)
        node_id = min(sims.drives)
        request = bytes([0x40, 0x41, 0x60, 0x00, 0, 0, 0, 0])  # upload 0x6041:00 (statusword)
        with drives_held(sims):
            probe.send_frame(0x600 + node_id, request)
            asked = time.time()  # (the virtual bus stamps a frame with the wall clock as it is sent)
            time.sleep(HELD)
        assert sims.drain()
        answers = [m for m in received(probe) if m.arbitration_id == 0x580 + node_id]
        assert len(answers) == 1 and answers[0].data[0] == 0x4B, answers  # expedited upload, 2 bytes
        assert answers[0].timestamp - asked < ANSWER_DELAY + 2e-3, answers[0].timestamp - asked  # not HELD later
        assert answers[0].timestamp >= asked - 1e-3
