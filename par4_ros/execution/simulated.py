"""A robot on a simulated clock, for tests and benchmarks of the execution without ROS or drives.

It is the Outputs and the clock of an Execution at once: sleep() advances time and publishes the
joints at `rate` Hz, `lag` s behind the command, as a servo that follows; sent pieces are played
with the bridge's contract (stamp = start, a later piece replaces the rest from its start on).
Optionally the first piece reaches the bridge `late_start` s late (the bridge starts it now and plays
the whole stream that much later), and drive_states (playback delay, following errors) are reported
every `drive_state_period` s, received `drive_state_lag` s after their stamp (a loaded machine), and
joint states can reach the node `state_lag` s after their stamps (a stalled process or DDS), and
carry the speeds `velocity(t)` gives (a servo's tail after the command has stopped). `refuse(piece)`
may return (code, message): the bridge then plays nothing of that piece, quick-stops a stream that was
playing, and answers `result_lag` s later (joint_trajectory_results).
"""
from __future__ import annotations

import math

import numpy as np

from ..codes import Code
from .feedback import RobotFeedback, sec_nanosec
from .runner import Event, Execution


class SimulatedRobot:
    def __init__(self, settings, q0, lag: float = 0.004, rate: float = 250.0, start: float = 1000.0):
        self.t = float(start)
        self.lag, self.period = lag, 1.0 / rate
        self.q_rest = np.asarray(q0, float)
        self.segments: list = []      # (start, t, q) as played
        self.pieces: list = []        # every piece sent
        self.events: list = []
        self.measured: list = []      # metrics
        self.references: list = []
        self.silent_after = math.inf  # no joint states from this time on (a bus gone quiet)
        self.offset = np.zeros(4)     # added to the reported joints (a joint that does not follow)
        self.cancel_at = math.inf
        self.robot = RobotFeedback(settings.model.joint_names, settings.timing["max_playback_delay"])
        self.next_state = self.t
        self.late_start = 0.0          # s the first piece reaches the bridge after its start time
        self.stream_delay = 0.0        # s the bridge plays pieces after their stamps ...
        self.delay_from = math.inf     # ... from this time on (when the first piece reached it)
        self.drive_state_period = math.inf
        self.drive_state_lag = 0.0
        self._reports: list = []       # (received at, stamp, measured, commanded, delay)
        self.state_lag = 0.0           # s from a joint state's stamp to its arrival at the node
        self._states: list = []        # (arrives at, stamp, measured, velocity)
        self.velocity = None           # t -> the joint speeds reported at t (rad/s); None: states without
        self.next_report = self.t
        self.refuse = None             # piece -> (code, message) where the bridge refuses it, else None
        self.result_lag = 0.002        # s from a piece's sending to the bridge's answer reaching the node
        self._answers: list = []       # (arrives at, sec, nanosec, code, message)

    @classmethod
    def at_pose(cls, settings, pose, **kwargs) -> tuple["SimulatedRobot", Execution]:
        """A robot resting at pose (x, y, z, yaw), its Execution, and a few joint states already in."""
        q0 = settings.kinematics.inverse(np.asarray(pose, dtype=float)[None, :]).q[0]
        robot = cls(settings, q0, **kwargs)
        execution = Execution(settings, robot.robot, robot, now=robot.now, sleep=robot.sleep)
        robot.sleep(0.05)
        return robot, execution

    def now(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        end = self.t + dt
        while self.next_state <= end:
            self.t = self.next_state
            if self.t < self.silent_after:
                measured = self.commanded(self.t - self.lag) + self.offset
                velocity = None if self.velocity is None else np.asarray(self.velocity(self.t), float)
                self._states.append((self.t + self.state_lag, self.t, measured, velocity))
                if math.isfinite(self.drive_state_period) and self.t >= self.next_report:
                    self._reports.append((self.t + self.drive_state_lag, self.t, measured,
                                          self.commanded(self.t),
                                          self.stream_delay if self.t >= self.delay_from else 0.0))
                    self.next_report = self.t + self.drive_state_period
            while self._states and self._states[0][0] <= self.t + 1e-12:
                _, stamp, measured, velocity = self._states.pop(0)
                self.robot.joint_state(measured, stamp, self.t, velocity)
            while self._answers and self._answers[0][0] <= self.t:
                _, sec, nanosec, code, message = self._answers.pop(0)
                self.robot.refusals.answer(sec, nanosec, "", int(code), message)
            while self._reports and self._reports[0][0] <= self.t:
                _, stamp, measured, commanded, delay = self._reports.pop(0)
                for k, name in enumerate(self.robot.joint_names):
                    self.robot.drive_state(name, 4, "OPERATION_ENABLED", float(measured[k]),
                                           float(commanded[k] - measured[k]), delay, stamp, self.t)
            self.next_state += self.period
        self.t = end

    def commanded(self, t: float) -> np.ndarray:
        playing = [s for s in self.segments[-4:] if s[0] <= t] or [s for s in self.segments if s[0] <= t]
        if not playing:
            return self.q_rest.copy()
        start, ts, qs = playing[-1]
        return np.array([np.interp(t - start, ts, qs[:, k]) for k in range(4)])

    # Outputs
    def send(self, piece) -> None:
        refusal = self.refuse(piece) if self.refuse is not None else None
        if refusal is not None:
            self.pieces.append(piece)
            self._answers.append((self.t + self.result_lag, *sec_nanosec(piece.start), *refusal))
            q = self.commanded(self.t)  # (a stream playing: quick stop, where it is)
            self.segments.append((self.t, np.array([0.0]), q[None, :]))
            return
        if not self.pieces and self.late_start > 0:
            self.stream_delay, self.delay_from = self.late_start, piece.start + self.late_start
        start = piece.start + self.stream_delay
        self.segments = [s for s in self.segments if s[0] < start] + [(start, piece.out_t, piece.out_q)]
        self.pieces.append(piece)

    def end_stream(self) -> None:
        """The bridge's answer to an empty trajectory: a stream still playing stops where it is."""
        self.stream_ends = getattr(self, "stream_ends", 0) + 1
        q = self.commanded(self.t)
        self.segments.append((self.t, np.array([0.0]), q[None, :]))

    def reference(self, X, wall) -> None:
        self.references.append((wall, X))

    def event(self, event, t, index, planned, code, message) -> None:
        self.events.append((Event(event), index, Code(code)))

    def metrics(self, data) -> None:
        self.measured.append(data)

    def cancel_requested(self) -> bool:
        return self.t >= self.cancel_at
