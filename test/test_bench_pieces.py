"""The bus-process stream of make bench sends its plan as the trajectory node does, one piece per cycle
(benchmarks/can.py plan_pieces, PieceFeeder): the pieces must be the plan, sample for sample, joined at
shared samples, each submitted ahead of its start at the plan's own time."""
import threading
import time

import numpy as np

from par4_ros.benchmarks.can import LEAD_IN, PieceFeeder, adept_plan, plan_pieces

Q_REST = np.array([0.6, 0.6, 0.6, 0.6])


def test_the_pieces_are_the_plan_joined_at_shared_samples():
    times, q, qd, qdd, info = adept_plan(Q_REST, 3.0)
    pieces = plan_pieces(times, q, qd, qdd, info["piece_starts"])
    assert len(pieces) == 1 + info["count"]  # the lead-in, then one per cycle
    assert pieces[0][0] == 0.0 and abs(pieces[1][0] - LEAD_IN) < 1e-9
    for (offset, t, *_), (next_offset, *_) in zip(pieces, pieces[1:]):
        assert t[0] == 0.0 and abs(offset + t[-1] - next_offset) < 1e-9  # each ends where the next begins
    for k in range(1, len(pieces) - 1):
        assert abs(pieces[k + 1][0] - pieces[k][0] - info["duration"]) < 1e-6  # a cycle each
    # Rebuilt from the pieces (each junction sample once): the plan itself
    rebuilt_t = np.concatenate([offset + t[:-1] for offset, t, *_ in pieces] + [[pieces[-1][0] + pieces[-1][1][-1]]])
    np.testing.assert_allclose(rebuilt_t, times, atol=1e-9)
    for column, whole in ((2, q), (3, qd), (4, qdd)):
        rebuilt = np.concatenate([piece[column][:-1] for piece in pieces] + [pieces[-1][column][-1:]])
        np.testing.assert_array_equal(rebuilt, whole)


class RecordingBus:
    def __init__(self, refuse_after=None):
        self.calls, self.refuse_after = [], refuse_after
        self.lock = threading.Lock()

    def submit_trajectory(self, t, q, qd, qdd, start_time=None):
        with self.lock:
            self.calls.append((time.monotonic(), start_time, len(t)))
            if self.refuse_after is not None and len(self.calls) > self.refuse_after:
                return 4, "drives not enabled"
        return 1, "accepted"


def wait_for_calls(bus, count, timeout=10.0):
    deadline = time.monotonic() + timeout
    while len(bus.calls) < count and time.monotonic() < deadline:
        time.sleep(0.01)


def test_each_piece_goes_ahead_of_its_start_at_the_plans_time():
    pieces = [(0.0, np.arange(3) * 0.1, None, None, None), (0.3, np.arange(3) * 0.1, None, None, None),
              (0.6, np.arange(3) * 0.1, None, None, None)]
    bus, origin, ahead = RecordingBus(), time.monotonic() + 0.6, 0.5
    feeder = PieceFeeder(bus, pieces, origin, ahead)
    wait_for_calls(bus, len(pieces))
    feeder.stop()
    assert [start for _, start, _ in bus.calls] == [origin + offset for offset, *_ in pieces]
    for (sent, start, _), (offset, *_) in zip(bus.calls, pieces):
        assert start - ahead - 0.005 <= sent < start  # not before its time to go, before its start
    assert not feeder.refused


def test_a_refused_piece_is_reported():
    pieces = [(0.0, np.arange(3) * 0.1, None, None, None), (0.05, np.arange(3) * 0.1, None, None, None)]
    bus = RecordingBus(refuse_after=1)
    feeder = PieceFeeder(bus, pieces, time.monotonic() + 0.5, 0.45)
    wait_for_calls(bus, len(pieces))
    feeder.stop()
    assert feeder.refused == ["piece at 0.050 s: drives not enabled"]


def test_a_piece_accepted_after_its_start_is_reported():
    pieces = [(0.0, np.arange(3) * 0.1, None, None, None)]
    bus = RecordingBus()
    feeder = PieceFeeder(bus, pieces, time.monotonic() - 0.2, 0.1)  # its time to go long past
    wait_for_calls(bus, 1)
    feeder.stop()
    assert len(feeder.refused) == 1 and "after its start" in feeder.refused[0], feeder.refused
