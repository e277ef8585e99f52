"""The bus process (issue 14): DriveMaster and the simulated drives in a process of their own, driven
through BusClient from this process, which plays the ROS node's part (no ROS here)."""
import os
import signal
import socket
import time

import numpy as np
import pytest
from drives_fixtures import bridge_parameters, quintic_move, wait_until

from par4_ros.benchmarks.can import stop_this_process
from par4_ros.codes import Code
from par4_ros.drives.bus_client import BusClient, BusProcessGone
from par4_ros.drives.status import Mode


@pytest.fixture
def bus(request):
    options = getattr(request, "param", {})
    client = BusClient(bridge_parameters(**options.get("params", {})), node_timeout=options.get("node_timeout", 0.0))
    try:
        client.wait_started()
        client.open()
        client.boot()
        ok, message = client.enable()
        assert ok, message
        yield client
    finally:
        client.close()


# The loaded 2-core VM can starve the bus process itself (normal scheduling here) for part of the 0.1 s.
@pytest.mark.flaky(reruns=2)
def test_a_stopped_node_process_costs_the_bus_nothing(bus):
    """SIGSTOP of the process that talks to the bus, during a stream: SYNC goes on and the arms move on
    along the trajectory sent ahead of time. (In one process with the node, nothing at all went on the
    bus while the node's process was stopped.)"""
    period = bus.config.sync_period
    q0 = bus.commanded
    t, p, v, a = quintic_move(q0, [0.3, -0.2, 0.25, -0.15], 0.8)
    bus.sims.record_arms(True)
    code, message = bus.submit_trajectory(t, p, v, a)
    assert code == Code.SUCCESS, message
    time.sleep(0.1)
    stopped, resumed = stop_this_process(0.1)
    assert resumed - stopped >= 0.1
    # (the stream pauses for the periods a loaded machine makes the bus miss: the end may take a while)
    assert wait_until(lambda: np.allclose(bus.commanded, p[-1], atol=1e-9), 30.0, step=0.05)
    times, _, arms = bus.sims.arm_trace()
    times, arms = np.array(times), np.array(arms)
    inside = (times > stopped) & (times < resumed)
    window = resumed - stopped
    # SYNCs all through the stop. (A loaded machine may make the bus process itself miss periods: not
    # the node's stop; the layout before issue 14 sent none at all while the node's process was stopped.)
    assert np.count_nonzero(inside) >= 0.2 * window / period, (np.count_nonzero(inside), window)
    gaps = np.diff(np.concatenate([[stopped], times[inside], [resumed]]))
    assert np.max(gaps) < 0.5 * window, np.max(gaps)
    # ... and the arms moved on along the trajectory meanwhile
    moved = np.max(np.abs(arms[inside][-1] - arms[inside][0]))
    assert moved > 0.01, moved
    assert not bus.faults


# On a loaded 2-core VM the stream (paused for the periods the bus process misses) may outlast the stop.
@pytest.mark.flaky(reruns=2)
@pytest.mark.parametrize("bus", [{"node_timeout": 0.3}], indirect=True)
def test_a_silent_node_is_quick_stopped_once_its_trajectory_has_played(bus):
    """The node stops answering (its process stopped) for longer than node_timeout: the bus plays the
    trajectory it has to its end, then quick-stops (nobody could halt the robot through ROS)."""
    q0 = bus.commanded
    t, p, v, a = quintic_move(q0, [0.1, -0.1, 0.1, -0.1], 0.2)
    bus.sims.record_arms(True)
    code, message = bus.submit_trajectory(t, p, v, a)
    assert code == Code.SUCCESS, message
    # (the stream pauses for periods the bus misses on a loaded machine: it may take longer than 0.2 s)
    stopped, resumed = stop_this_process(1.5)
    assert wait_until(lambda: bus.mode == Mode.QUICK_STOP, 10.0, step=0.05)
    log = list(bus.fault_log)
    _, _, arms = bus.sims.arm_trace()
    assert [cause for _, _, cause in log] == [log[0][2]] and "ROS node silent" in log[0][2], log
    assert stopped < log[0][1] < resumed, (stopped, log[0][1], resumed)  # while the node was stopped
    # not before the trajectory had ended: the arms got to its end (a quick stop mid-way stops them short)
    assert np.allclose(arms[-1], p[-1], atol=2e-3), (arms[-1], p[-1])


def test_a_bus_process_that_dies_is_said_by_every_call(bus):
    os.kill(bus.pid, signal.SIGKILL)
    assert wait_until(lambda: not bus.alive, 5.0)
    with pytest.raises(BusProcessGone, match=rf"bus process {bus.pid} ended \(exit code -9\)"):
        bus.snapshot()
    ok, message = True, ""
    with pytest.raises(BusProcessGone):
        ok, message = bus.enable()


def test_an_answer_held_up_on_this_side_is_no_silence_of_the_bus_process(bus):
    """A request's time runs out while its answer is already here, not yet handed over (this process was
    stopped with its reader: on the real stack a 6 s SIGSTOP of the can_bridge node logged "bus process
    ... did not answer measurements_since within 5.0 s" against a bus process that had answered): the
    answer is taken, no false alarm. A bus process that is stopped itself is still said within the time,
    and silent_for() says for how long."""
    import threading

    results, spans = [], []

    def ask(timeout=0.1):
        begun = time.monotonic()  # (in the asking thread: however late it starts on a loaded machine)
        try:
            results.append(bus.request("server", "ping", timeout=timeout))
        except BusProcessGone as error:
            results.append(error)
        spans.append((begun, time.monotonic()))

    os.kill(bus.pid, signal.SIGSTOP)  # the request goes out and waits ...
    asker = threading.Thread(target=ask, args=(0.6,))
    asker.start()
    time.sleep(0.2)
    bus._futures_lock.acquire()  # noqa: SLF001 - ... its answer, taken in by the reader, is not handed over
    try:
        os.kill(bus.pid, signal.SIGCONT)
        time.sleep(0.8)  # past the request's time
    finally:
        bus._futures_lock.release()  # noqa: SLF001
    asker.join(5.0)
    assert len(results) == 1 and isinstance(results[0], float), results

    time.sleep(1.2)  # nothing asked meanwhile: the last answer is older than the silence that is reported
    os.kill(bus.pid, signal.SIGSTOP)
    try:
        asker = threading.Thread(target=ask)
        asker.start()
        assert wait_until(lambda: bus.silent_for() > 0.05, 2.0)
        asker.join(5.0)
        begun, ended = spans[1]
        assert len(results) == 2 and isinstance(results[1], BusProcessGone), results
        assert "did not answer ping within 0.1 s" in str(results[1])
        # no grace for a process that answers nothing (the grace is SILENCE_REPORTED, 1 s, more)
        assert ended - begun < 0.1 + 0.8, ended - begun
        slow = threading.Thread(target=ask, args=(3.0,))  # (answered once the bus process goes on)
        slow.start()
        time.sleep(1.0)
        before = time.monotonic()
        silent = bus.silent_for()
        # since the first request it left unanswered (sent before its 0.1 s ran out, at ended - 0.1 at the
        # latest), not since the one waiting now (sent after `ended`)
        assert before - ended + 0.1 <= silent <= time.monotonic() - begun, (silent, before - ended, begun)
    finally:
        os.kill(bus.pid, signal.SIGCONT)
    slow.join(5.0)
    assert len(results) == 3 and isinstance(results[2], float), results
    assert bus.silent_for() < 0.5


def test_answers_waiting_in_the_socket_are_no_silence_of_the_bus_process(bus):
    """After a stop of the node's process (SIGSTOP), its threads go on in any order: the diagnostics can ask
    silent_for() before the reader has taken in the answers waiting in the socket. The bus process did
    answer: no silence (it published a false ERROR "bus process ... has not answered for N s")."""
    import threading

    from par4_ros.drives.bus_client import SILENCE_REPORTED

    connection, gate = bus.connection, threading.Event()

    class HeldReader:
        """The connection, with the reader's next recv held (as a stopped thread would be) until `gate`."""

        def __getattr__(self, name):
            return getattr(connection, name)

        def recv(self):
            gate.wait(30.0)
            return connection.recv()

    results = []
    bus.connection = HeldReader()
    try:
        results.append(bus.request("server", "ping"))  # the reader's next recv is the held one
        asker = threading.Thread(target=lambda: results.append(bus.request("server", "ping", timeout=20.0)))
        asked = time.monotonic()
        asker.start()
        assert wait_until(lambda: connection.poll(0), 5.0)  # the answer is here, not taken in
        time.sleep(max(0.0, asked + SILENCE_REPORTED + 0.2 - time.monotonic()))  # past the silence reported
        assert connection.poll(0) and len(results) == 1
        assert bus.silent_for() == 0.0
    finally:
        gate.set()
    asker.join(5.0)
    assert len(results) == 2 and all(isinstance(r, float) for r in results), results
    bus.connection = connection
    assert bus.silent_for() == 0.0


def test_a_closed_connection_stops_the_drives_and_ends_the_bus_process():
    """The node's process dies: the end of its connection closes the bus in order and ends the process."""
    client = BusClient(bridge_parameters())
    client.wait_started()
    client.open()
    client.boot()
    assert client.enable()[0]
    client._socket.shutdown(socket.SHUT_RDWR)  # noqa: SLF001 - what the death of the node's process does
    try:
        assert client.process.wait(timeout=10.0) == 0
    finally:
        if client.process.poll() is None:
            client.process.kill()


def test_a_node_that_asks_late_still_gets_every_sample_at_its_rate(bus):
    """measurements_since: the node's joint_states come from the bus process's history of complete TPDO
    sets, thinned to the publish rate on a steady grid; a node that was stopped for 0.3 s gets the samples
    of the stop (oldest first, each with its own SYNC time) instead of a gap, at the same rate."""
    spacing = 0.005  # 200 Hz from 500 Hz SYNC
    first, due = bus.measurements_since(-1)
    assert len(first) == 1  # a first call: the newest only, not the seconds before it
    tick = first[0].tick
    stopped, resumed = stop_this_process(0.3)
    assert resumed - stopped >= 0.3
    late, due = bus.measurements_since(tick, first[0].time + spacing, spacing)
    times = np.array([m.time for m in late])
    ticks = np.array([m.tick for m in late])
    assert np.all(np.diff(ticks) > 0) and ticks[0] > tick
    steps = np.diff(times)
    # On the 5 ms grid: about 4 or 6 ms apart (two or three 2 ms periods, SYNC jitter on top), 5 ms on
    # average; never two samples of one grid step
    assert np.all(steps >= 0.5 * spacing), steps
    assert abs(np.median(steps) - spacing) <= bus.config.sync_period, steps
    assert abs((times[-1] - times[0]) / (len(times) - 1) - spacing) <= 0.2 * spacing, steps
    covered = times[(times > stopped) & (times < resumed)]
    assert len(covered) >= 0.5 * (resumed - stopped) / spacing, (len(covered), resumed - stopped)
    again, _ = bus.measurements_since(ticks[-1], due, spacing)
    assert all(m.tick > ticks[-1] for m in again)
    assert all(np.all(np.isfinite(m.position)) for m in late)


@pytest.mark.parametrize("bus", [{"params": {"feedforward": "full"}}], indirect=True)
def test_trajectories_with_the_full_torque_model_are_taken_in_the_order_they_came(bus):
    """With feedforward full each trajectory's torques take a while, so the bus process checks them off
    its request loop; it did so in a thread each, and a short piece sent right after a long one was
    queued first, then dropped by the long one (which replaces what starts at or after its start)."""
    import threading

    q0 = bus.commanded
    long_move = quintic_move(q0, [0.1, -0.1, 0.1, -0.1], 1.0)
    short_move = quintic_move(long_move[1][-1], [0.05, 0.05, -0.05, 0.05], 0.1)
    start = time.monotonic() + 0.3
    answers = {}

    def submit(name, move, at):
        answers[name] = bus.submit_trajectory(*move, start_time=at)

    sent = threading.Event()
    send = bus.connection.send

    def send_and_tell(message):
        send(message)
        if message[2] == "submit_trajectory":
            sent.set()

    bus.connection.send = send_and_tell
    first = threading.Thread(target=submit, args=("long", long_move, start))
    first.start()
    assert sent.wait(5.0)  # the long one is on its way: the short one goes after it, before its answer
    submit("short", short_move, start + float(long_move[0][-1]))
    first.join(timeout=10.0)
    assert answers["long"][0] == Code.SUCCESS and answers["short"][0] == Code.SUCCESS, answers
    assert wait_until(lambda: np.allclose(bus.commanded, short_move[1][-1], atol=1e-6), 5.0, step=0.05), \
        (bus.commanded, short_move[1][-1], long_move[1][-1])


def _allowed_cpus(pid: int) -> dict[int, set[int]]:
    """Per thread of process pid: the CPUs it may run on (/proc/PID/task/TID/status Cpus_allowed_list)."""
    allowed = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/status", encoding="ascii") as status:
                line = next(row for row in status if row.startswith("Cpus_allowed_list:"))
        except (FileNotFoundError, ProcessLookupError):
            continue  # a thread that ended meanwhile (the bus process's boot request, ...)
        cpus = set()
        for part in line.split(":", 1)[1].strip().split(","):
            low, _, high = part.partition("-")
            cpus.update(range(int(low), int(high or low) + 1))
        allowed[int(tid)] = cpus
    return allowed


LAST_CPU = max(os.sched_getaffinity(0))


@pytest.mark.parametrize("bus", [{"params": {"realtime_cpu": LAST_CPU}}], indirect=True)
def test_realtime_cpu_puts_every_thread_of_the_bus_process_on_that_cpu(bus):
    """realtime_cpu: the SYNC thread and every thread that may hold the interpreter lock it waits for
    (receive, requests, heartbeat, watchdog) on the one CPU, those started after the set-up (SYNC at
    open) included. One left on the other CPU makes the bus wait whenever the host stalls that CPU
    while it holds the lock (measured: README, "The SYNC loop at 1 kHz")."""
    allowed = _allowed_cpus(bus.pid)
    # main (requests), watchdog, submissions, drives' heartbeat, receive, SYNC at least
    assert len(allowed) >= 6, allowed
    assert all(cpus == {LAST_CPU} for cpus in allowed.values()), allowed
    assert f"all threads on CPU {LAST_CPU}" in "; ".join(bus.realtime)


def test_without_realtime_cpu_the_bus_process_keeps_every_cpu():
    client = BusClient(bridge_parameters())
    try:
        client.wait_started()
        client.open()
        assert all(cpus == os.sched_getaffinity(0) for cpus in _allowed_cpus(client.pid).values())
    finally:
        client.close()


def test_the_bus_process_says_whether_it_got_sched_fifo_as_its_threads_run():
    """realtime_fifo (what the node decides the intake's priority on) is how the bus process's threads
    run, read from the kernel, whether this machine permits SCHED_FIFO or refuses it; without a
    realtime_priority it is False."""
    for priority, asked in ((3, True), (0, False)):
        client = BusClient(bridge_parameters(realtime_priority=priority))
        try:
            client.wait_started()
            runs_fifo = os.sched_getscheduler(client.pid) == os.SCHED_FIFO
            assert client.realtime_fifo is runs_fifo, client.realtime
            assert runs_fifo or not asked or any("not permitted" in note for note in client.realtime), client.realtime
            assert asked or not runs_fifo
        finally:
            client.close()


def test_a_cpu_that_is_not_there_is_said_and_the_bus_runs_on_any():
    client = BusClient(bridge_parameters(realtime_cpu=1023))
    try:
        client.wait_started()
        assert any(note.startswith("CPU 1023 not available") for note in client.realtime), client.realtime
        client.open()
        client.boot()
        assert all(cpus == os.sched_getaffinity(0) for cpus in _allowed_cpus(client.pid).values())
    finally:
        client.close()


_HISTORY_LOOP = """
import collections, gc, sys
from par4_ros.drives import bus_process
gc.collect()
gc.freeze()
if sys.argv[1] == "hook":
    gc.callbacks.append(bus_process.freeze_young_survivors)

class Sample:  # a tracked object per tick, as the master's Measurement history keeps 1024 of them
    def __init__(self, tick):
        self.tick, self.values = tick, [tick, tick + 1]

history = collections.deque(maxlen=1024)
trace = []  # and a record that grows (as the drives' arm trace): young collections keep coming
for tick in range(30000):
    history.append(Sample(tick))
    trace.append([tick])
print(len(gc.get_objects(generation=1)) + len(gc.get_objects(generation=2)))
"""


def test_after_each_collection_the_survivors_are_frozen_so_no_older_generation_builds_up():
    """The bus process's gc hook (bus_process.freeze_young_survivors): a loop keeping a history of
    tracked objects leaves nothing in generations 1 and 2 for a collection of theirs to scan (counted
    objects, not time); without the hook the same loop leaves thousands there (1-2 ms per collection
    in the SYNC thread at 1 kHz, a missed period each)."""
    import subprocess
    import sys

    def older_objects(mode: str) -> int:
        done = subprocess.run([sys.executable, "-c", _HISTORY_LOOP, mode], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 0, done.stderr
        return int(done.stdout.split()[-1])

    assert older_objects("plain") > 1000  # the premise: the history piles up in the older generations
    assert older_objects("hook") < 100


_CHURN_LOOP = """
import collections, gc, sys
from par4_ros.drives import bus_process
gc.collect()
gc.freeze()
gc.callbacks.append(bus_process.freeze_young_survivors)
scanned = []
gc.callbacks.append(lambda phase, info: phase == "start" and scanned.append(len(gc.get_objects(generation=0))))
if sys.argv[1] == "young":
    gc.disable()  # bus_process.young_collections: the loop collects every 10 ticks itself

class Sample:  # a tracked object per tick, as the master's Measurement history keeps 1024 of them
    def __init__(self, tick):
        self.tick, self.values = tick, [tick, tick + 1]

history = collections.deque(maxlen=1024)  # churn: each new sample frees the oldest
trace = []  # and a record that grows slowly (as the drives' arm trace): the count moves, slowly
for tick in range(30000):
    history.append(Sample(tick))
    if tick % 10 == 0:
        trace.append([tick])
    if sys.argv[1] == "young" and tick % 10 == 9:
        gc.collect(0)
print(len(scanned), max(scanned, default=0))
"""


def test_collected_every_few_ticks_the_young_generation_holds_only_their_survivors():
    """bus_process.young_collections: a history that churns (each tick's sample frees the oldest) hardly
    moves the collector's own count (allocations minus deallocations), so the young generation fills with the whole history before a
    collection scans it (thousands of objects: 1-2.4 ms with the interpreter lock held, measured in the
    bus process at 1 kHz). Collected by the loop itself every 10 ticks, each collection finds those
    ticks' survivors (counted objects, not time)."""
    import subprocess
    import sys

    def collections_and_largest(mode: str) -> tuple[int, int]:
        done = subprocess.run([sys.executable, "-c", _CHURN_LOOP, mode], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 0, done.stderr
        count, largest = done.stdout.split()[-2:]
        return int(count), int(largest)

    count, largest = collections_and_largest("automatic")
    assert largest > 1000, (count, largest)  # the premise: the whole history young at a collection
    count, largest = collections_and_largest("young")
    assert count >= 2900 and largest < 100, (count, largest)


def test_the_sync_thread_collects_the_young_generation_right_after_its_ticks():
    """The bus process turns automatic collection off and has the SYNC thread collect every
    young_collection_every ticks, after a tick's work (streaming.py): the collections come from that
    thread, about one per so many ticks, and none from any other."""
    import gc
    import threading

    from drives_fixtures import bridge
    from par4_ros.drives import bus_process

    seen = []
    record = lambda phase, info: phase == "start" and seen.append(threading.current_thread().name)  # noqa: E731
    enabled = gc.isenabled()
    with bridge(sync_period=0.002) as (master, _):
        ticks = master.stats.ticks
        gc.callbacks.append(record)
        try:
            bus_process.young_collections(master, spacing=0.01)  # every 5 ticks
            assert not gc.isenabled() and master.young_collection_every == 5
            time.sleep(0.3)
            ticks = master.stats.ticks - ticks
        finally:
            gc.callbacks.remove(record)
            master.young_collection_every = 0
            if enabled:
                gc.enable()
    assert set(seen) == {"can-master-sync"}, set(seen)
    assert ticks // 5 - 3 <= len(seen) <= ticks // 5 + 3, (len(seen), ticks)


def test_the_bus_process_runs_without_transparent_huge_pages(bus):
    """numpy asks for huge pages for arrays of 4 MB and more; in the bus process a fault in one compacts
    memory with the interpreter lock held (bus_process.no_huge_pages): the kernel says THP_enabled 0
    for it."""
    with open(f"/proc/{bus.pid}/status", encoding="ascii") as status:
        fields = dict(line.split(":", 1) for line in status if ":" in line)
    if "THP_enabled" not in fields:
        pytest.skip("this kernel does not say (THP_enabled in /proc/PID/status since Linux 5.0)")
    assert fields["THP_enabled"].strip() == "0"
    assert "no transparent huge pages" in "; ".join(bus.realtime)



def test_trajectories_are_checked_below_the_bus_threads_and_above_the_nodes_intake():
    """The thread that checks the node's trajectories runs one priority below the bus's own threads,
    which at the same SCHED_FIFO priority would wait for each check to end, and never at or below the
    node's real-time intake (bus_process.trajectory_intake_priority)."""
    from par4_ros.drives.bus_process import INTAKE_PRIORITY, other_threads_priority, submission_priority

    assert [submission_priority(p) for p in (80, 4, 3, 2)] == [78, 2, 2, 1]
    for priority in range(3, 99):
        assert INTAKE_PRIORITY < submission_priority(priority) < priority
        assert submission_priority(priority) <= other_threads_priority(priority)


def test_the_bus_process_says_which_thread_is_which_and_where_its_sync_stalled(bus):
    """threads(): the bus process's own threads by name, each one of its tasks;
    stall_spans(): a stop of the bus process itself (SIGSTOP, 60 ms) is a stall whose span lies on this
    machine's monotonic clock, inside the stop (a loaded machine may add stalls of its own)."""
    threads = bus.threads()
    tasks = {int(task) for task in os.listdir(f"/proc/{bus.pid}/task")}
    lasting = ("MainThread", "can-master-sync", "can-master-rx", "bus-submit")  # (a request's thread may end)
    assert set(lasting) <= set(threads), threads
    assert {threads[name] for name in lasting} <= tasks, (threads, tasks)
    with open(f"/proc/{bus.pid}/task/{threads['can-master-sync']}/stat", encoding="ascii") as stat:
        assert stat.read().split()[0] == str(threads["can-master-sync"])
    before = {tuple(span) for span in bus.stall_spans()}
    stopped = time.monotonic()
    os.kill(bus.pid, signal.SIGSTOP)
    try:
        time.sleep(0.06)
    finally:
        resumed = time.monotonic()  # (before SIGCONT: the SYNC thread wakes after it)
        os.kill(bus.pid, signal.SIGCONT)
    assert wait_until(lambda: any(end - start >= 0.05 for start, end in bus.stall_spans()), 5.0)
    new = [span for span in map(tuple, bus.stall_spans()) if span not in before and span[1] - span[0] >= 0.05]
    (start, end), = new
    assert stopped - bus.config.sync_period <= start < end and resumed <= end < resumed + 1.0, (stopped, resumed, new)


def test_a_trajectory_sent_before_a_halt_is_never_played_after_it():
    """The bus process checks trajectories in a queue of their own and serves a halt at once: a trajectory
    still in that queue when the node halts (and enables again) is refused, not played after the halt.
    The bus server runs here in a thread; its master's checks wait until the halt and the enable have
    both been answered, which is the order a loaded bus process can take them in."""
    import multiprocessing
    import threading

    from par4_ros.drives.bus_process import BusServer

    ours, theirs = multiprocessing.Pipe()
    server = BusServer(theirs, {"params": bridge_parameters()})
    checks_may_go = threading.Event()
    check = server.master.submit_trajectory

    def held_check(*args, **kwargs):
        assert checks_may_go.wait(10.0)
        return check(*args, **kwargs)

    server.master.submit_trajectory = held_check
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    numbers = iter(range(1, 1000))
    answers = {}

    def ask(name, *args, wait=True, **kwargs):
        number = next(numbers)
        ours.send((number, "master", name, args, kwargs))
        while wait and number not in answers:
            assert ours.poll(10.0), f"no answer to {name}"
            identifier, ok, value = ours.recv()
            answers[identifier] = (ok, value)
        return number

    def answer(number):
        return answers[number][1]

    try:
        ask("open")
        ask("boot")
        assert answer(ask("enable"))[0], answers
        q0 = server.master.commanded.copy()
        move = quintic_move(q0, [0.2, -0.1, 0.1, -0.2], 0.5)
        sent = ask("submit_trajectory", *move, start_time=time.monotonic() + 0.2, wait=False)
        assert answer(ask("halt"))[0]
        assert answer(ask("enable"))[0], answers  # enabled again before the trajectory's checks ran
        checks_may_go.set()
        while sent not in answers:
            assert ours.poll(10.0)
            identifier, ok, value = ours.recv()
            answers[identifier] = (ok, value)
        ok, (code, message) = answers[sent]
        assert ok and code == Code.DRIVE_FAULT and "halt" in message, answers[sent]
        assert not server.master.player.busy
        # ... and one sent after the halt plays
        assert answer(ask("submit_trajectory", *move))[0] == Code.SUCCESS
    finally:
        checks_may_go.set()
        ours.send((None, "server", "close", (), {}))
        serving.join(timeout=5.0)
        server.close()


def test_without_a_sync_thread_the_bus_process_still_collects_its_young_generation():
    """No automatic collection in the bus process: the SYNC thread collects. Before the bus is opened (or
    while drives reboot, or a kernel SYNC is lost) there is none, and the watchdog thread collects
    instead, about once per bus_process.IDLE_COLLECTION: reference cycles made then are freed, not kept
    for as long as that lasts."""
    import gc
    import multiprocessing
    import threading
    import weakref

    from par4_ros.drives import bus_process

    class Cyclic:
        pass

    ours, theirs = multiprocessing.Pipe()
    server = bus_process.BusServer(theirs, {"params": bridge_parameters()})
    enabled = gc.isenabled()
    serving = threading.Thread(target=server.serve, daemon=True)
    seen = []
    record = lambda phase, info: phase == "start" and seen.append(threading.current_thread().name)  # noqa: E731
    try:
        bus_process.young_collections(server.master)
        gc.callbacks.append(record)
        serving.start()
        cycle = Cyclic()
        cycle.itself = cycle
        gone = weakref.ref(cycle)
        del cycle
        assert wait_until(lambda: gone() is None, 3 * bus_process.IDLE_COLLECTION, step=0.05)
        assert not gc.isenabled() and "bus-node-watchdog" in seen, seen  # (the bus was never opened)
    finally:
        if record in gc.callbacks:
            gc.callbacks.remove(record)
        server.master.young_collection_every = 0
        if enabled:
            gc.enable()
        ours.send((None, "server", "close", (), {}))
        serving.join(timeout=5.0)
        server.close()


@pytest.mark.parametrize("bus", [{"params": {"gripper_output": {"joint": 2, "bit": 17}}}], indirect=True)
def test_a_gripper_switch_is_mapped_after_the_trajectory_that_came_before_it(bus):
    """A late trajectory (stamped 0.2 s ago) starts a stream that plays that much later; a gripper switch
    for it, sent while the bus process still checks the trajectory (4001 points, the torque model on each),
    is mapped onto the bus's clock after it, with that delay: due in 0.5 s of plan time plus the delay.
    Mapped before it (with no stream playing yet) it would fire the delay early, 0.3 s from now."""
    import re
    import threading

    from drives_fixtures import quintic_move

    late = 0.2
    t, p, v, a = quintic_move(bus.commanded, [0.05, 0.0, 0.0, 0.0], 4.0, dt=0.001)
    start = time.monotonic() - late
    answers = {}
    submitting = threading.Thread(target=lambda: answers.update(
        trajectory=bus.submit_trajectory(t, p, v, a, start_time=start)))
    submitting.start()
    time.sleep(0.002)  # the trajectory's request is on its way first
    ok, text = bus.submit_gripper_switch(start + late + 0.3, True, "p1")  # 0.3 s from now on the plan clock
    asked = time.monotonic()
    submitting.join(10.0)
    code, message = answers["trajectory"]
    assert code == Code.SUCCESS and message.startswith("late"), message
    assert ok, text
    delay = float(re.search(r"started now, (\d+) ms after", message).group(1)) / 1e3
    in_s = float(re.search(r"in (\d+) ms", text).group(1)) / 1e3
    # with the stream's delay (>= 0.2 s): 0.3 s + delay from when it was asked, give or take the check's time
    assert delay >= late and in_s > 0.3 + 0.5 * delay, (in_s, delay, asked)
