"""cycle_recorder: record the configured topics into a rosbag2 MCAP bag (ros2 run par4_ros cycle_recorder).

Subscriptions are raw (rclpy hands over the CDR bytes, nothing is deserialised) and every callback
only appends to the queue of a writer thread (par4_ros.bag.QueuedBagWriter), so the disk never
blocks ROS. A callback also takes whatever else is already waiting on its subscription: rclpy's
executors cost far more per callback than per message taken, and this is what lets one Python
process keep up with 10^4 messages per second. SIGINT/SIGTERM (run_node) close the bag: the
queue is drained, the MCAP summary and metadata.yaml are written. metadata.yaml is also written when
the bag opens and at every flush, so a recorder killed with SIGKILL leaves a bag that loses at most
the last flush_interval + reorder_window.

A bag is split as `ros2 bag record --max-bag-duration/--max-bag-size` splits it (max_bag_duration,
max_bag_size; settable while recording): each storage file closed at its limit takes its chunk
index with it, so a recorder left running keeps bounded memory (par4_ros.bag.split).

Each topic's bag channel is created with its first message, with the QoS of the publishers known
then (the ROS graph is looked at again at that moment); publishers that appear later are added to
the topic's offered_qos_profiles in metadata.yaml at the next discovery look.
"""
from __future__ import annotations

import importlib
import sys
import pathlib
import time
from typing import Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.msg import SetParametersResult

from ..bag import BagError, BagWriter, QueuedBagWriter, normalize_type_name, qos_profile, type_info
from ..bag.split import MAX_BAGFILE_DURATION_S, MAX_BAGFILE_SIZE, check_split_limits
from ..config import ConfigError, config_path, load_parameters
from .common import declare_config_parameters, run_node

NODE_NAME = "cycle_recorder"
MAX_BATCH = 2000   # messages taken per callback at most, so one busy topic cannot starve the rest
_SOURCE_CONFIG = pathlib.Path(__file__).resolve().parents[2] / "config"
RANGES = {
    "chunk_size": (1024, 1 << 30),
    "qos_depth": (1, 1_000_000),
    "max_queue": (1, 100_000_000),
    "flush_interval": (0.05, 600.0),
    "discovery_period": (0.05, 60.0),
    "reorder_window": (0.0, 10.0),
    "max_bag_duration": (0, MAX_BAGFILE_DURATION_S),   # 0 = no split; max_bag_size's floor: check_split_limits
    "max_bag_size": (0, MAX_BAGFILE_SIZE),
}
SPLIT_LIMITS = ("max_bag_duration", "max_bag_size")
READ_ONLY = ("topics", "topic_types", "output", "compression", "chunk_size", "qos_depth", "max_queue",
             "reorder_window")
DESCRIPTIONS = {
    "topics": "topics to record (relative names take the node's namespace)",
    "topic_types": "types paired with topics (pkg/msg/Type); '' = discover from the graph",
    "output": "bag directory to create; '' = par4_cycles_<date-time> in the working directory",
    "compression": "MCAP chunk compression: zstd, lz4 or none",
    "chunk_size": "bytes of messages per MCAP chunk",
    "qos_depth": "history depth of every subscription",
    "max_queue": "messages waiting for the writer thread before new ones are dropped (and counted)",
    "flush_interval": "s between forced chunk flushes (bounds what a crash can lose)",
    "discovery_period": "s between looks at the graph for topics without a subscription yet (and new publishers' QoS)",
    "reorder_window": "s of receive time over which messages are put in log-time order before they are written",
    "max_bag_duration": "s of log time per storage file before the next one starts (0 = no split), "
                        "as ros2 bag record --max-bag-duration",
    "max_bag_size": "bytes per storage file before the next one starts (0 = no split, else >= 65536), "
                    "as ros2 bag record --max-bag-size",
}


def recorder_defaults() -> dict[str, Any]:
    """The ros__parameters of config/recorder.yaml (the source tree's until an install provides it)."""
    path = config_path("recorder.yaml")
    if not path.is_file():
        path = _SOURCE_CONFIG / "recorder.yaml"
    return load_parameters(path)


def message_class(type_name: str):
    """The rclpy message class of pkg/msg/Type."""
    package, _, base = normalize_type_name(type_name).split("/")
    try:
        return getattr(importlib.import_module(f"{package}.msg"), base)
    except (ImportError, AttributeError) as error:
        raise BagError(f"message type {type_name} is not importable here ({error}); "
                       "source the workspace that provides it") from error


def _policy_name(policy) -> str:
    return getattr(policy, "name", str(policy)).lower()


def _offered_profile(qos) -> dict[str, Any]:
    def nanoseconds(duration) -> int | None:
        value = getattr(duration, "nanoseconds", None)
        return None if value is None or value <= 0 or value >= 0x7FFFFFFF_FFFFFFFF else int(value)

    return qos_profile(
        history=_policy_name(qos.history), depth=int(qos.depth),
        reliability=_policy_name(qos.reliability), durability=_policy_name(qos.durability),
        deadline_ns=nanoseconds(qos.deadline), lifespan_ns=nanoseconds(qos.lifespan),
        liveliness=_policy_name(qos.liveliness),
        liveliness_lease_duration_ns=nanoseconds(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions))


class _Recording:
    """One recorded topic: its subscription and bag channel."""

    def __init__(self, name: str, type_name: str) -> None:
        self.name = name
        self.type_name = type_name
        self.msg_class = None
        self.subscription = None
        self.channel_id: int | None = None
        self.reliability = ReliabilityPolicy.RELIABLE
        self.received = 0
        self.offered: list[dict] = []   # offered QoS profiles of the publishers seen so far


class CycleRecorder(Node):
    def __init__(self, **node_kwargs) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        defaults = recorder_defaults()
        declare_config_parameters(self, defaults, ranges=RANGES, descriptions=DESCRIPTIONS, read_only=READ_ONLY)
        settings = {name: self.get_parameter(name).value for name in defaults}
        topics = list(settings["topics"] or [])
        types = list(settings["topic_types"] or [])
        if types and len(types) != len(topics):
            raise ConfigError(f"topic_types has {len(types)} entries but topics has {len(topics)}; "
                              "pair them one to one (or leave topic_types empty)")
        if not topics:
            raise ConfigError("topics is empty: nothing to record")
        self._recordings: dict[str, _Recording] = {}
        for index, topic in enumerate(topics):
            full_name = self.resolve_topic_name(str(topic))
            type_name = str(types[index]) if types else ""
            if type_name:
                type_name = normalize_type_name(type_name)
            if full_name in self._recordings:
                raise ConfigError(f"topic {full_name} is listed twice")
            self._recordings[full_name] = _Recording(full_name, type_name)

        try:
            check_split_limits(settings["max_bag_duration"], settings["max_bag_size"])
        except BagError as error:
            raise ConfigError(str(error)) from error
        output = str(settings["output"]) or time.strftime("par4_cycles_%Y_%m_%d-%H_%M_%S")
        self.bag_path = pathlib.Path(output).expanduser().resolve()
        writer = BagWriter(self.bag_path, compression=str(settings["compression"]),
                           chunk_size=int(settings["chunk_size"]),
                           custom_data={"recorder": f"{self.get_namespace().rstrip('/')}/{NODE_NAME}"},
                           max_bagfile_duration_ns=int(settings["max_bag_duration"]) * 1_000_000_000,
                           max_bagfile_size=int(settings["max_bag_size"]))
        writer.open()
        self._writer = QueuedBagWriter(writer, max_queue=int(settings["max_queue"]),
                                       flush_interval=float(settings["flush_interval"]),
                                       reorder_window=float(settings["reorder_window"]))
        self._qos_depth = int(settings["qos_depth"])
        self._closed = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._discover()
        self._discovery_timer = self.create_timer(float(settings["discovery_period"]), self._discover)
        self._split_limits = {name: int(settings[name]) for name in SPLIT_LIMITS}
        self.get_logger().info(f"recording {len(self._recordings)} topics to {self.bag_path}"
                               f" ({_split_text(**self._split_limits)})")

    # -- parameters ----------------------------------------------------------------------------
    def _on_set_parameters(self, parameters) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name in READ_ONLY:
                return SetParametersResult(successful=False,
                                           reason=f"{parameter.name} is fixed once the bag is open")
            if parameter.name in ("flush_interval", "discovery_period"):
                value = parameter.value
                lo, hi = RANGES[parameter.name]
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
                    return SetParametersResult(successful=False,
                                               reason=f"{parameter.name} must be a number in [{lo}, {hi}] s")
        limits = dict(self._split_limits)
        for parameter in parameters:
            if parameter.name in SPLIT_LIMITS:   # integers: rclpy refuses another type before this
                limits[parameter.name] = int(parameter.value)
        try:
            check_split_limits(limits["max_bag_duration"], limits["max_bag_size"])
        except BagError as error:
            return SetParametersResult(successful=False, reason=str(error))
        if limits != self._split_limits:
            self._writer.set_split_limits(limits["max_bag_duration"] * 1_000_000_000, limits["max_bag_size"])
            self._split_limits = limits
            self.get_logger().info(f"bag {self.bag_path}: {_split_text(**limits)} from the next message on")
        for parameter in parameters:
            if parameter.name == "flush_interval":
                self._writer.flush_interval = float(parameter.value)
            elif parameter.name == "discovery_period":
                self._discovery_timer.timer_period_ns = int(float(parameter.value) * 1e9)
        return SetParametersResult(successful=True)

    # -- subscriptions -------------------------------------------------------------------------
    def _discover(self) -> None:
        """Subscribe to configured topics whose type is known, adapting QoS to the publishers found."""
        if self._closed:
            return
        graph_types = None
        for recording in self._recordings.values():
            publishers = self.get_publishers_info_by_topic(recording.name)
            self._note_publishers(recording, publishers)
            if not recording.type_name:
                if graph_types is None:
                    graph_types = dict(self.get_topic_names_and_types())
                candidates = graph_types.get(recording.name, [])
                if not candidates:
                    continue
                if len(candidates) > 1:
                    self.get_logger().warn(f"{recording.name} has several types {candidates}; "
                                           f"recording {candidates[0]}", once=True)
                recording.type_name = normalize_type_name(candidates[0])
            # A reliable subscription does not match a best-effort publisher: follow the publishers.
            best_effort = any(info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for info in publishers)
            reliability = ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE
            if recording.subscription is not None and reliability == recording.reliability:
                continue
            try:
                self._subscribe(recording, reliability, publishers)
            except BagError as error:
                self.get_logger().error(f"cannot record {recording.name}: {error}", once=True)

    def _note_publishers(self, recording: _Recording, publishers) -> None:
        """Add the QoS of publishers not seen before to the topic's offered profiles."""
        added = False
        for info in publishers:
            profile = _offered_profile(info.qos_profile)
            if profile not in recording.offered:
                recording.offered.append(profile)
                added = True
        if added and recording.type_name:
            self._writer.declare_topic(recording.name, recording.type_name, recording.offered)

    def _channel(self, recording: _Recording) -> int:
        """The topic's bag channel, created with its first message (the publishers' QoS known by then)."""
        if recording.channel_id is None:
            if not recording.offered:   # the graph may not have shown the publisher yet: look again
                self._note_publishers(recording, self.get_publishers_info_by_topic(recording.name))
            recording.channel_id = self._writer.add_topic(recording.name, recording.type_name, recording.offered)
        return recording.channel_id

    def _subscribe(self, recording: _Recording, reliability, publishers) -> None:
        if recording.msg_class is None:
            recording.msg_class = message_class(recording.type_name)
        type_info(recording.type_name)   # an unknown type fails here, not at its first message
        self._writer.declare_topic(recording.name, recording.type_name, recording.offered)
        if recording.subscription is not None:
            self.destroy_subscription(recording.subscription)
            self.get_logger().info(f"{recording.name}: re-subscribing as {reliability.name.lower()} "
                                   "to match its publishers")
        durable = bool(publishers) and all(info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                           for info in publishers)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self._qos_depth, reliability=reliability,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE)
        recording.reliability = reliability
        recording.subscription = self.create_subscription(
            recording.msg_class, recording.name, self._make_callback(recording), qos, raw=True,
            callback_group=MutuallyExclusiveCallbackGroup())

    def _make_callback(self, recording: _Recording):
        submit = self._writer.submit

        def on_message(data: bytes, info) -> None:
            channel_id = recording.channel_id if recording.channel_id is not None else self._channel(recording)
            # Take the rest of what is waiting too (one executor dispatch for many messages); the
            # exclusive callback group keeps the executor from taking on this subscription meanwhile.
            subscription = recording.subscription
            count = 0
            while data is not None and count < MAX_BATCH:
                # log time = DDS receive time, publish time = the sender's stamp, as rosbag2 records them
                stamps = info if isinstance(info, dict) else {}
                received = int(stamps.get("received_timestamp", 0)) or time.time_ns()
                submit(channel_id, received, data, int(stamps.get("source_timestamp", 0)) or None)
                count += 1
                data = None
                if subscription is None or self._closed:
                    break
                try:
                    with subscription.handle:
                        taken = subscription.handle.take_message(recording.msg_class, True)
                except Exception:  # noqa: BLE001 (subscription destroyed while closing)
                    break
                if taken is not None:
                    data, info = taken
            recording.received += count

        return on_message

    # -- status and shutdown -------------------------------------------------------------------
    def message_counts(self) -> dict[str, int]:
        """Messages received per full topic name (so far)."""
        return {name: recording.received for name, recording in self._recordings.items()}

    @property
    def dropped(self) -> int:
        return self._writer.dropped

    def subscribed_topics(self) -> list[str]:
        return [name for name, recording in self._recordings.items() if recording.subscription is not None]

    def close(self) -> None:
        """Stop taking messages, write what is queued, close the bag. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
        except BagError as error:
            self.get_logger().error(f"bag {self.bag_path} may be incomplete: {error}")
            return
        counts = self._writer.writer.topic_counts()
        summary = ", ".join(f"{name} {count}" for name, count in counts.items()) or "no topics"
        files = self._writer.writer.file_count
        text = (f"bag {self.bag_path} closed: {self._writer.writer.message_count} messages ({summary}) in "
                f"{files} file{'s' if files != 1 else ''}; "
                f"dropped {self._writer.dropped}"
                + (f", {self._writer.late} arrived after the stop" if self._writer.late else ""))
        if self.context.ok():
            self.get_logger().info(text)
        else:  # after SIGINT the context is gone and rosout with it
            print(f"[INFO] [{NODE_NAME}]: {text}", file=sys.stderr, flush=True)

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def _split_text(max_bag_duration: int, max_bag_size: int) -> str:
    limits = ([f"{max_bag_duration} s"] if max_bag_duration else []) + \
             ([f"{max_bag_size} bytes"] if max_bag_size else [])
    return f"a new file every {' or '.join(limits)}" if limits else "one file, no split"


def main(args: list[str] | None = None) -> int:
    try:
        # One thread: the callbacks only queue bytes, and a thread pool's hand-offs and GIL contention
        # cost more than they parallelise (about 15 % more CPU per message, measured at 2e4 msg/s).
        return run_node(CycleRecorder, args, executor="single")
    except (BagError, ConfigError) as error:
        print(f"cycle_recorder: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
