"""An independently written bag of a synthetic run, for the analysis tests.

Written with rosbags' own writer and typestore (not par4_ros.bag), laid out like the real system:
cycle_events, joint_trajectory (one per cycle, points every 2 ms), joint_states at 1 kHz, under a
namespace. The plan is an analytic closed path with known derivatives; 'measured' is the plan
delayed by `delay`, optionally with a known bump past the far end point in +x.

With `stalls` the measured copy is played as the CAN bridge plays it when its SYNC loop stalls: at
each (plan time since t_start, pause) the bridge's clock stops for the pause (no joint_states or
drive_states then) and the playback delay grows by it, so plan time p plays at wall time p + d;
drive_states (4 drives, every 20 ms) then publish playback_delay d and each drive's following error
(commanded on the bridge's clock minus actual), and cycle_events carry the trajectory node's estimate
of the wall time (the delay known `estimate_lag` s earlier). `delay_field=False` writes drive_states
of an older DriveState without playback_delay. `slow=(p_from, p_to, factor)` plays the plan times
in [p_from, p_to) since t_start `factor` times slower (a starved bus process: a SYNC late at every
step, the delay growing all along), as a stall after every 2 ms of plan, on top of `stalls`.
`late_start=pause`: the bridge starts the first trajectory `pause` s late (it arrived late) and
meanwhile goes on publishing joint_states at the start pose with a playback_time that runs on with
the old delay, as if it were playing; then it plays from the start, the delay grown by the pause (its
plan clock goes back). The ground truth holds only the samples of the playback itself.

Imperfect recordings: `runs` (cycles per run) adds RUN_START/RUN_END events and restarts the cycle
index per run; `halt=(k, fraction)` stops the robot `fraction` into cycle k (0-based over the whole
bag): the trajectory node sends a stop (a hold at the halted pose), publishes CYCLE_START k without
its end and RUN_END with DRIVE_FAULT; the drives report QUICK_STOP_ACTIVE from then on and the
measured joints stay where they stopped. With `halt_unnoticed=True` the trajectory node does not
notice: its events and plan go on as planned, only the drives and the joints stop. `cut=(t0, t1)`
drops joint_states, playback_time and drive_states stamped in [t0, t1) (a bridge restart);
`record_from=t` drops every message received before t (a recording started mid-run).
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass

import numpy as np

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.msg import get_types_from_msg

MSG_DIR = pathlib.Path(__file__).resolve().parents[1] / "par4_msgs_spec" / "msg"


def typestore(delay_field=True):
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in ("ErrorCode", "CycleEvent", "CycleMetrics", "DriveState"):
        text = (MSG_DIR / f"{name}.msg").read_text()
        if name == "DriveState" and not delay_field:
            text = "\n".join(line for line in text.splitlines()
                             if not line.startswith("float64 playback_delay") and not line.startswith("  "))
        types.update(get_types_from_msg(text, f"par4_msgs/msg/{name}"))
    store.register(types)
    return store


@dataclass
class SyntheticPath:
    """A closed Adept-like path of period T: across and back in x (a cycloidal profile each way, at
    rest with zero acceleration at both end points) while z rises by H and comes down (b = u^2 / 4,
    u = 1 - cos 2 pi tau) in each half; tau = 2 t / T within a half."""

    length: float = 0.305
    height: float = 0.025
    period: float = 0.400
    z0: float = -0.875

    def state(self, t):
        """X, Xd, Xdd, Xddd (N, 4) at times t since the cycle start (at rest outside [0, T])."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.period)
        L, H, half = self.length, self.height, self.period / 2
        second = t > half
        tau = np.where(second, t - half, t) / half
        rate = 1.0 / half
        a = 2 * np.pi * tau
        s = tau - np.sin(a) / (2 * np.pi)
        s1, s2, s3 = 1 - np.cos(a), 2 * np.pi * np.sin(a), 4 * np.pi ** 2 * np.cos(a)
        direction = np.where(second, -1.0, 1.0)
        x = np.where(second, L / 2 - L * s, -L / 2 + L * s)
        u, u1, u2, u3 = 1 - np.cos(a), 2 * np.pi * np.sin(a), 4 * np.pi ** 2 * np.cos(a), -8 * np.pi ** 3 * np.sin(a)
        b, b1, b2, b3 = u * u / 4, u * u1 / 2, (u1 * u1 + u * u2) / 2, (3 * u1 * u2 + u * u3) / 2
        zeros = np.zeros_like(t)
        make = lambda p, q: np.stack([p, zeros, q, zeros], axis=1)  # noqa: E731
        X = make(x, self.z0 + H * b)
        Xd = make(direction * L * s1 * rate, H * b1 * rate)
        Xdd = make(direction * L * s2 * rate ** 2, H * b2 * rate ** 2)
        Xddd = make(direction * L * s3 * rate ** 3, H * b3 * rate ** 3)
        return X, Xd, Xdd, Xddd


def _time(store, seconds: float):
    Time = store.types["builtin_interfaces/msg/Time"]
    total = int(round(seconds * 1e9))
    return Time(sec=total // 1_000_000_000, nanosec=total % 1_000_000_000)


def reported_cycle_time(k: int) -> float:
    """The cycle time the synthetic trajectory node reports for cycle k (cycle_metrics): distinct per
    cycle, so a report joined to the wrong cycle shows."""
    return 0.3 + 1e-4 * k


def write_run(path, kinematics, *, cycles=3, delay=0.004, bump=0.0, bump_width=0.004, namespace="/par4",
              extra_namespaces=(),
              storage="mcap", t_start=1000.0, gap=0.0, path_shape: SyntheticPath | None = None,
              topics=("cycle_events", "joint_trajectory", "joint_states"), stalls=(), estimate_lag=0.03,
              delay_field=True, runs=None, run_gap=0.3, halt=None, halt_unnoticed=False, cut=None,
              record_from=None, slow=None, late_start=None):
    """Write the bag; returns a dict of the ground truth the tests compare with."""
    shape = path_shape or SyntheticPath()
    store = typestore(delay_field)
    if slow:
        stalls = sorted((*stalls, *slow_playback(*slow)))
    if late_start:
        stalls = sorted((*stalls, (-0.0005, late_start)))   # off the 1 kHz grid, as the tests' STALLS
    clock = BridgeClock(t_start, stalls)
    if stalls and "drive_states" not in topics and "playback_time" not in topics:
        topics = (*topics, "drive_states")
    T = store.types
    Header = T["std_msgs/msg/Header"]
    Duration = T["builtin_interfaces/msg/Duration"]
    runs = list(runs) if runs else None
    if runs:
        cycles = sum(runs)
    run_of = [r for r, count in enumerate(runs or [cycles]) for _ in range(count)]
    index_in_run = [k - sum((runs or [cycles])[:run_of[k]]) for k in range(cycles)]
    starts = [t_start + k * (shape.period + gap) + run_of[k] * (run_gap if runs else 0.0) for k in range(cycles)]
    halt_time = starts[halt[0]] + halt[1] * shape.period if halt else None
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    joint_names = ["joint_0", "joint_1", "joint_2", "joint_3"]
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {}
        types = {"cycle_events": "par4_msgs/msg/CycleEvent",
                 "cycle_metrics": "par4_msgs/msg/CycleMetrics",
                 "joint_trajectory": "trajectory_msgs/msg/JointTrajectory",
                 "reference_pose": "geometry_msgs/msg/PoseStamped",
                 "joint_states": "sensor_msgs/msg/JointState",
                 "drive_states": "par4_msgs/msg/DriveState",
                 "playback_time": "sensor_msgs/msg/TimeReference"}
        for ns in (namespace, *extra_namespaces):
            for rel in topics:
                conns[(ns, rel)] = writer.add_connection(f"{ns}/{rel}", types[rel], typestore=store)
        messages = []  # (log_time_ns, connection key, msg)

        def add(rel, seconds, msg):
            for ns in (namespace, *extra_namespaces):
                if (ns, rel) in conns:
                    messages.append((int(round(seconds * 1e9)), (ns, rel), msg))

        ErrorCode = T["par4_msgs/msg/ErrorCode"]
        Event = T["par4_msgs/msg/CycleEvent"]
        def event(kind, when, index, planned_duration=shape.period, code=1, message=""):
            add("cycle_events", when, Event(header=Header(stamp=_time(store, when), frame_id=""), event=kind,
                                            cycle_index=index, planned_duration=planned_duration,
                                            code=ErrorCode(val=code, message=message)))

        stopped = halt is not None and not halt_unnoticed
        if runs:
            for r, count in enumerate(runs):
                first = run_of.index(r)
                event(0, starts[first] - 0.1, 0, count * shape.period)
                last = first + count - 1
                if stopped and first <= halt[0] <= last:
                    event(3, halt_time + 0.2, max(0, index_in_run[halt[0]] - 1), 0.0, -14, "drive fault: halted")
                elif not (stopped and halt[0] < first):
                    code, message = (-14, "drive fault: halted") if halt is not None and halt[0] <= last else (1, "")
                    event(3, starts[last] + shape.period + 0.05, index_in_run[last], 0.0, code, message)
                    # As the trajectory node does: every cycle's metrics at the end of the goal, just
                    # before RUN_END (long after the first cycles could be measured).
                    for k in range(first, last + 1):
                        add("cycle_metrics", starts[last] + shape.period + 0.049, T["par4_msgs/msg/CycleMetrics"](
                            header=Header(stamp=_time(store, starts[k]), frame_id=""), cycle_index=index_in_run[k],
                            cycle_time=reported_cycle_time(k), planned_cycle_time=shape.period,
                            peak_speed=0.0, peak_acceleration=0.0, peak_jerk=0.0, max_tracking_error=0.0,
                            max_tool_tracking_error=0.0, overshoot=0.0, peak_torques=np.zeros(4),
                            torque_limits=np.zeros(4)))
        for k, start in enumerate(starts):
            index = index_in_run[k]
            if stopped and k > halt[0]:
                break
            for kind, planned in ((1, start), (2, start + shape.period)):
                if stopped and k == halt[0] and kind == 2:
                    continue
                event(kind, clock.estimated_wall(planned, estimate_lag), index)
            # The plan: IK of the analytic path, 2 ms points, joint rates from the Jacobians.
            tfs = np.arange(0.0, shape.period + 1e-9, 0.002)
            X, Xd, Xdd, _ = shape.state(tfs)
            q = kinematics.inverse(X).q
            qd = kinematics.joint_velocities(X, q, Xd)
            qdd = kinematics.joint_accelerations(X, q, Xd, Xdd)
            Point = T["trajectory_msgs/msg/JointTrajectoryPoint"]
            points = [Point(positions=q[i].copy(), velocities=qd[i].copy(), accelerations=qdd[i].copy(),
                            effort=np.zeros(0), time_from_start=Duration(sec=int(tfs[i]),
                                                                         nanosec=int(round((tfs[i] % 1) * 1e9))))
                      for i in range(len(tfs))]
            for i in range(len(tfs)):
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=X[i, 0], y=X[i, 1], z=X[i, 2]),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
                add("reference_pose", start + tfs[i], T["geometry_msgs/msg/PoseStamped"](
                    header=Header(stamp=_time(store, start + tfs[i]), frame_id="par4_base"), pose=pose))
            add("joint_trajectory", start - 0.05, T["trajectory_msgs/msg/JointTrajectory"](
                header=Header(stamp=_time(store, start), frame_id="par4_base"), joint_names=joint_names,
                points=points))
        if stopped:   # the stop: a hold at the halted pose, replacing the rest of the plan
            q_hold = kinematics.inverse(plan_pose([halt_time], starts, shape)).q[0]
            Point = T["trajectory_msgs/msg/JointTrajectoryPoint"]
            hold = [Point(positions=q_hold.copy(), velocities=np.zeros(4), accelerations=np.zeros(4),
                          effort=np.zeros(0), time_from_start=Duration(sec=0, nanosec=int(i * 2_000_000)))
                    for i in range(50)]
            add("joint_trajectory", halt_time, T["trajectory_msgs/msg/JointTrajectory"](
                header=Header(stamp=_time(store, halt_time), frame_id="par4_base"), joint_names=joint_names,
                points=hold))
        # Measured: the plan delayed, at 1 kHz (wall clock) from before the first start to after the
        # last end, none during the bridge's stalls; p: the plan time played at each sample.
        t_meas = np.arange(starts[0] - 0.05, starts[-1] + shape.period + 0.1 + clock.total, 0.001)
        t_meas = t_meas[~clock.stalled(t_meas)]
        if cut:
            t_meas = t_meas[(t_meas < cut[0]) | (t_meas >= cut[1])]
        p_meas = clock.plan_time(t_meas)
        X_meas = measured_pose(p_meas if halt is None else np.minimum(p_meas, halt_time + delay), starts, shape,
                               delay, bump, bump_width)
        q_meas = kinematics.inverse(X_meas).q
        t_pub, p_pub, q_pub = t_meas, p_meas, q_meas
        if late_start:   # holding at the start pose while the plan clock seems to run
            waiting = np.arange(starts[0] - 0.05, starts[0] + late_start, 0.001)
            waiting = waiting[(waiting > starts[0] - 0.0005) & (waiting < starts[0] - 0.0005 + late_start)]
            order = np.argsort(np.concatenate((t_meas, waiting)), kind="stable")
            t_pub = np.concatenate((t_meas, waiting))[order]
            p_pub = np.concatenate((p_meas, waiting))[order]
            q_pub = np.concatenate((q_meas, np.repeat(q_meas[:1], waiting.size, axis=0)))[order]
        JointState = T["sensor_msgs/msg/JointState"]
        TimeReference = T["sensor_msgs/msg/TimeReference"]
        for i, t in enumerate(t_pub):
            add("joint_states", t, JointState(header=Header(stamp=_time(store, t), frame_id=""), name=joint_names,
                                             position=q_pub[i].copy(), velocity=np.zeros(4),
                                             effort=np.zeros(0)))
            # the bridge's plan-clock time of each measurement, stamped as the joint state
            add("playback_time", t, TimeReference(header=Header(stamp=_time(store, t), frame_id=""),
                                                  time_ref=_time(store, float(p_pub[i])), source="synthetic"))
        t_drive = np.arange(starts[0] - 0.043, t_meas[-1], 0.020)
        t_drive = t_drive[~clock.stalled(t_drive)]
        if cut:
            t_drive = t_drive[(t_drive < cut[0]) | (t_drive >= cut[1])]
        p_drive = clock.plan_time(t_drive)
        # Commanded on the bridge's clock minus actual (the servos' lag).
        following = kinematics.inverse(plan_pose(p_drive, starts, shape)).q - \
            kinematics.inverse(measured_pose(p_drive, starts, shape, delay, bump, bump_width)).q
        if "drive_states" in topics:
            DriveState = T["par4_msgs/msg/DriveState"]
            for i, t in enumerate(t_drive):
                halted = halt is not None and t >= halt_time
                for joint, name in enumerate(joint_names):
                    fields = dict(header=Header(stamp=_time(store, t), frame_id=""), joint_name=name,
                                  node_id=joint + 1, state=5 if halted else 4,
                                  state_name="QUICK_STOP_ACTIVE" if halted else "OPERATION_ENABLED", statusword=0x1237,
                                  mode_of_operation=8, nmt_state="OPERATIONAL", heartbeat_ok=True,
                                  last_emcy_code=0, last_emcy_text="", trajectory_source="trajectory", position=0.0, velocity=0.0, torque=0.0,
                                  following_error=float(following[i, joint]))
                    if delay_field:
                        fields["playback_delay"] = float(clock.delay(t))
                    add("drive_states", t, DriveState(**fields))
        messages.sort(key=lambda item: item[0])
        if record_from is not None:
            messages = [m for m in messages if m[0] >= int(round(record_from * 1e9))]
        for log_time, key, msg in messages:
            writer.write(conns[key], log_time, store.serialize_cdr(msg, msg.__msgtype__))
    return {"starts": starts, "shape": shape, "delay": delay, "bump": bump, "t_meas": t_meas,
            "X_meas": X_meas, "q_meas": q_meas, "p_meas": p_meas, "clock": clock, "t_drive": t_drive,
            "following_error": following, "halt_time": halt_time, "run_of": run_of, "index_in_run": index_in_run}


def slow_playback(p_from, p_to, factor, step=0.002):
    """Stalls that play [p_from, p_to) of plan `factor` times slower: a pause of (factor - 1) steps
    after each step (half a millisecond off the 1 kHz grid of joint_states, as in the tests' STALLS)."""
    return [(float(p) + 0.0005, (factor - 1.0) * step) for p in np.arange(p_from, p_to - 1e-9, step)]


class BridgeClock:
    """The bridge's playback: plan time p plays at wall p + d; d grows by each stall's pause, which
    starts when the plan clock reaches the stall's plan time (given since t_start)."""

    def __init__(self, t_start, stalls):
        self.plan_at = np.array([t_start + p for p, _ in stalls], dtype=float)
        self.pause = np.array([pause for _, pause in stalls], dtype=float)
        before = np.concatenate(([0.0], np.cumsum(self.pause)))
        self.wall_at = self.plan_at + before[:-1]      # wall time each stall begins
        self.resume = self.wall_at + self.pause        # and ends
        self.after = before[1:]                        # delay from each resume on
        self.total = float(before[-1])

    def delay(self, t):
        """Delay in force at wall time t (the new value from the resume on)."""
        index = np.searchsorted(self.resume, np.asarray(t, dtype=float), side="right")
        return np.concatenate(([0.0], self.after))[index]

    def stalled(self, t):
        t = np.asarray(t, dtype=float)[..., None]
        return np.any((t > self.wall_at) & (t < self.resume), axis=-1)

    def plan_time(self, t):
        return np.asarray(t, dtype=float) - self.delay(t)

    def wall(self, p):
        """Wall time at which plan time p plays (a stall at exactly p: after it)."""
        index = np.searchsorted(self.plan_at, np.asarray(p, dtype=float), side="right")
        return np.asarray(p, dtype=float) + np.concatenate(([0.0], self.after))[index]

    def estimated_wall(self, p, lag):
        """The trajectory node's stamp for plan time p: p plus the delay it knew `lag` s before."""
        index = np.searchsorted(self.plan_at, float(p) - lag, side="right")
        return float(p + np.concatenate(([0.0], self.after))[index])

    def added(self, p_from, p_to):
        """Pause added while plan times in [p_from, p_to) played."""
        inside = (self.plan_at >= p_from) & (self.plan_at < p_to)
        return float(self.pause[inside].sum())


def plan_pose(t, starts, shape):
    """Planned X at absolute times t (the path of whichever cycle covers t)."""
    t = np.asarray(t, dtype=float)
    index = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
    return shape.state(t - np.asarray(starts)[index])[0]


def measured_pose(t, starts, shape, delay, bump=0.0, bump_width=0.004):
    X = plan_pose(np.asarray(t) - delay, starts, shape)
    if bump:
        for start in starts:
            centre = start + shape.period / 2 + delay  # the far end point, reached late by the delay
            X[:, 0] += bump * np.exp(-((np.asarray(t) - centre) / bump_width) ** 2)
    return X
