"""cycle_recorder with real rclpy: in-process publishers -> recorder -> bag read back independently."""
import collections
import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from par4_ros.bag import BagReader


def _wait_until(condition, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached in {timeout} s")
        time.sleep(0.01)


def _recorder(tmp_path, namespace, **overrides):
    from rclpy.parameter import Parameter

    from par4_ros.nodes.cycle_recorder_node import CycleRecorder

    parameters = [Parameter("output", value=str(tmp_path / "bag"))]
    parameters += [Parameter(name, value=value) for name, value in overrides.items()]
    return CycleRecorder(namespace=namespace, parameter_overrides=parameters)


def test_records_the_configured_topics_with_counts_and_content(ros, executor, tmp_path):
    from par4_msgs.msg import CycleEvent
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    namespace = f"/rec{os.getpid()}"
    recorder = _recorder(tmp_path, namespace,
                         topics=["joint_states", "cycle_events", "chatter", "lossy"],
                         topic_types=["sensor_msgs/msg/JointState", "par4_msgs/msg/CycleEvent", "", ""])
    executor.add_node(recorder)
    publisher_node = ros.create_node("recorder_test_publisher", namespace=namespace)
    executor.add_node(publisher_node)
    states = publisher_node.create_publisher(JointState, "joint_states", 100)
    events = publisher_node.create_publisher(CycleEvent, "cycle_events", 10)
    chatter = publisher_node.create_publisher(String, "chatter", 10)          # type found in the graph
    lossy = publisher_node.create_publisher(String, "lossy",                  # best effort: must still match
                                            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    full = {name: f"{namespace}/{name}" for name in ("joint_states", "cycle_events", "chatter", "lossy")}
    _wait_until(lambda: set(recorder.subscribed_topics()) == set(full.values()), what="all subscriptions")
    _wait_until(lambda: states.get_subscription_count() and events.get_subscription_count()
                and chatter.get_subscription_count() and lossy.get_subscription_count(), what="matching")
    # Both ends must have matched (the publisher side usually sees it first) before counting.
    _wait_until(lambda: all(r.subscription.get_publisher_count() > 0 for r in recorder._recordings.values()),
                what="recorder side matching")

    for i in range(300):
        msg = JointState(name=["joint_0", "joint_1", "joint_2", "joint_3"], position=[0.001 * i, 0.0, 0.0, 0.0])
        msg.header.stamp.sec = i
        states.publish(msg)
        if i % 100 == 0:
            events.publish(CycleEvent(event=CycleEvent.CYCLE_START, cycle_index=i // 100, planned_duration=0.28))
            chatter.publish(String(data=f"hello {i}"))
            lossy.publish(String(data=f"lossy {i}"))
        if i % 50 == 0:
            time.sleep(0.005)
    expected = {full["joint_states"]: 300, full["cycle_events"]: 3, full["chatter"]: 3}
    _wait_until(lambda: all(recorder.message_counts()[k] >= v for k, v in expected.items())
                and recorder.message_counts()[full["lossy"]] >= 1, what="all messages received")

    # Rejected parameter updates leave the recorder running with its settings.
    from rclpy.parameter import Parameter

    result = recorder.set_parameters([Parameter("flush_interval", value=-1.0)])[0]
    assert not result.successful
    result = recorder.set_parameters([Parameter("output", value="/tmp/elsewhere")])[0]
    assert not result.successful and "output" in result.reason
    assert recorder.set_parameters([Parameter("flush_interval", value=0.2)])[0].successful

    recorder.close()
    assert recorder.dropped == 0
    with BagReader(recorder.bag_path) as bag:
        counts = {t.name: t.message_count for t in bag.topics()}
        assert {k: counts[k] for k in expected} == expected
        positions = [m.message.position[0] for m in bag.messages([full["joint_states"]])]
        chatter_text = [m.message.data for m in bag.messages([full["chatter"]])]
        types = {t.name: t.type_name for t in bag.topics()}
    assert positions == pytest.approx([0.001 * i for i in range(300)])
    assert chatter_text == ["hello 0", "hello 100", "hello 200"]
    assert types[full["cycle_events"]] == "par4_msgs/msg/CycleEvent"
    info = yaml.safe_load((recorder.bag_path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in info["topics_with_message_count"]}
    # Every topic carries its publishers' QoS, also those created after the recorder subscribed,
    # in metadata.yaml and in the MCAP channel (the graph reports no history/depth for remote ends).
    assert offered[full["lossy"]][0]["reliability"] == "best_effort"
    for name in full.values():
        assert offered[name] and all(p["durability"] == "volatile" for p in offered[name]), name
    assert offered[full["joint_states"]][0]["reliability"] == "reliable"
    from mcap.reader import make_reader

    with open(next(recorder.bag_path.glob("*.mcap")), "rb") as stream:
        summary = make_reader(stream).get_summary()
    for channel in summary.channels.values():
        assert yaml.safe_load(channel.metadata["offered_qos_profiles"]), channel.topic


def test_qos_of_a_publisher_that_appears_later_is_added(ros, executor, tmp_path):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    namespace = f"/qos{os.getpid()}"
    recorder = _recorder(tmp_path, namespace, topics=["status"], topic_types=["std_msgs/msg/String"],
                         discovery_period=0.1)
    executor.add_node(recorder)
    node = ros.create_node("qos_test_publisher", namespace=namespace)
    executor.add_node(node)
    first = node.create_publisher(String, "status", 10)
    _wait_until(lambda: first.get_subscription_count() > 0, what="matching")
    first.publish(String(data="one"))
    _wait_until(lambda: recorder.message_counts()[f"{namespace}/status"] >= 1, what="first message")
    node.create_publisher(String, "status", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                                                        durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def profiles():
        info = yaml.safe_load((recorder.bag_path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return info["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"]

    recorder._writer.writer.flush()
    _wait_until(lambda: (recorder._writer.writer.flush() or True) and len(profiles()) == 2, timeout=10,
                what="second publisher's QoS in metadata.yaml")
    assert {(p["reliability"], p["durability"]) for p in profiles()} == {("reliable", "volatile"),
                                                                        ("best_effort", "transient_local")}
    recorder.close()


def _start_recorder(namespace, bag_path, *parameters):
    command = [sys.executable, "-m", "par4_ros.nodes.cycle_recorder_node", "--ros-args", "-r", f"__ns:={namespace}",
               "-p", f"output:={bag_path}"]
    for parameter in parameters:
        command += ["-p", parameter]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


_METADATA_SEEN: dict = {}   # metadata.yaml path -> ((mtime, size), counts): parsed once per version


def _flushed_counts(bag_path) -> dict[str, int]:
    """Messages per topic in the bag's metadata.yaml (rewritten at every flush); {} while absent.
    Parsed only when the file changed (polled, the parse would take the recorder's CPU)."""
    path = bag_path / "metadata.yaml"
    try:
        stat = path.stat()
        version = (stat.st_mtime_ns, stat.st_size)
        seen = _METADATA_SEEN.get(path)
        if seen is not None and seen[0] == version:
            return seen[1]
        info = yaml.safe_load(path.read_text())["rosbag2_bagfile_information"]
        counts = {entry["topic_metadata"]["name"]: int(entry["message_count"])
                  for entry in info.get("topics_with_message_count") or []}
    except (OSError, yaml.YAMLError, TypeError, KeyError):
        return {}   # not written yet, or caught mid-write
    _METADATA_SEEN[path] = (version, counts)
    return counts


@pytest.mark.parametrize("split", [False, True], ids=["one_file", "split"])
def test_sigkill_loses_at_most_the_last_flush_interval(ros, executor, tmp_path, split):
    """A recorder killed mid-run (no chance to close the bag) leaves metadata.yaml and MCAP files
    that hold every message received up to the last flush; a bag split every second, its finished
    files and the last one up to its last flush."""
    from sensor_msgs.msg import JointState

    flush, window, rate = 0.2, 0.25, 500.0
    namespace = f"/kill{os.getpid()}{'s' if split else ''}"
    bag_path = tmp_path / "bag"
    process = _start_recorder(namespace, bag_path, f"flush_interval:={flush}", f"reorder_window:={window}",
                              f"max_bag_duration:={1 if split else 0}")
    try:
        node = ros.create_node("kill_test_publisher", namespace=namespace)
        executor.add_node(node)
        publisher = node.create_publisher(JointState, "joint_states", 1000)
        _wait_until(lambda: publisher.get_subscription_count() > 0, timeout=30, what="recorder subscription")
        time.sleep(0.5)
        published, start = 0, time.monotonic()
        while time.monotonic() - start < (3.5 if split else 2.0):
            publisher.publish(JointState(name=["joint_0", "joint_1", "joint_2", "joint_3"],
                                         position=[float(published)] * 4))
            published += 1
            time.sleep(1.0 / rate)
        process.send_signal(signal.SIGKILL)
        process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == -signal.SIGKILL
    assert (bag_path / "metadata.yaml").is_file()
    with BagReader(bag_path) as bag:
        positions = [m.message.position[0] for m in bag.messages([f"{namespace}/joint_states"])]
        assert bag.truncated   # no footer: the bag was never closed
        listed = {t.name: t.message_count for t in bag.topics()}
        files = bag.files()
    assert positions == [positions[0] + i for i in range(len(positions))]   # nothing lost in between
    # Split: files of less than 1 s of log time each, all finished but the last (killed mid-file).
    assert [f.finished for f in files] == [True] * (len(files) - 1) + [False]
    assert len(files) >= 3 if split else len(files) == 1
    assert sum(f.message_count for f in files) == len(positions)
    assert all(f.end_ns - f.start_ns < 1_000_000_000 for f in files[:-1]) if split else True
    # Lost: what arrived in the last flush interval and reorder window (plus a loaded VM's slack).
    lost = published - 1 - positions[-1]
    assert lost <= (flush + window + 0.5) * rate, (published, positions[-1])
    assert 0 < listed[f"{namespace}/joint_states"] <= len(positions)


@pytest.mark.parametrize("split", [False, True], ids=["one_file", "split"])
def test_killed_recorder_bag_analyses_like_the_original(ros, executor, tmp_path, split):
    """A synthetic run replayed into a recorder process that is then killed with SIGKILL: the
    unfinished bag (no footer, metadata from the last flush) analyses like the original; split
    every second (the replay spread over 3 s), the same across its files."""
    from rosbags.highlevel import AnyReader
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from par4_ros.analysis import analyze_bag
    from par4_ros.kinematics import Par4Kinematics
    from par4_ros.model import Par4Model
    from par4_ros.nodes.cycle_recorder_node import message_class
    from synthetic_run import write_run

    original = tmp_path / "original"
    write_run(original, Par4Kinematics(Par4Model.load()), cycles=2, delay=0.003, namespace="/src")
    namespace = f"/killed{os.getpid()}{'s' if split else ''}"
    bag_path = tmp_path / "bag"
    process = _start_recorder(namespace, bag_path, "flush_interval:=0.2", f"max_bag_duration:={1 if split else 0}")
    try:
        node = ros.create_node("killed_replay_publisher", namespace=namespace)
        executor.add_node(node)
        publishers = {}
        with AnyReader([original]) as reader:
            for connection in reader.connections:
                publishers[connection.topic] = node.create_publisher(
                    message_class(connection.msgtype), connection.topic.rsplit("/", 1)[1],
                    QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
            raw = [(connection.topic, bytes(data)) for connection, _, data in reader.messages()]
        _wait_until(lambda: all(p.get_subscription_count() > 0 for p in publishers.values()), timeout=30,
                    what="recorder subscriptions")
        time.sleep(1.0)   # both ends matched
        pause = 3.0 / (len(raw) / 200) if split else 0.01
        for index, (topic, data) in enumerate(raw):
            publishers[topic].publish(data)
            if index % 200 == 0:
                time.sleep(pause)
        # Every message received and flushed (metadata.yaml counts them), then the kill.
        expected = collections.Counter(f"{namespace}/{topic.rsplit('/', 1)[1]}" for topic, _ in raw)
        _wait_until(lambda: all(_flushed_counts(bag_path).get(t, 0) >= n for t, n in expected.items()),
                    timeout=30, what=f"a flush with every replayed message ({dict(expected)})")
        process.send_signal(signal.SIGKILL)
        process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    ours, theirs = analyze_bag(bag_path), analyze_bag(original)
    assert ours.truncated
    with BagReader(bag_path) as bag:
        files = bag.files()
    assert len(files) >= 3 if split else len(files) == 1
    assert [f.finished for f in files] == [True] * (len(files) - 1) + [False]
    assert ours.storage_files == len(files)
    assert len(ours.cycles) == len(theirs.cycles) == 2
    for a, b in zip(ours.cycles, theirs.cycles):
        assert a.row() == pytest.approx(b.row(), nan_ok=True)


def test_bad_configuration_is_refused_with_a_reason(ros, tmp_path):
    from par4_ros.config import ConfigError

    with pytest.raises(ConfigError, match="topic_types"):
        _recorder(tmp_path, "/bad", topics=["a", "b"], topic_types=["std_msgs/msg/String"])


def test_bad_split_limits_are_refused_at_start_and_on_set(ros, tmp_path):
    """max_bag_duration / max_bag_size: out of range or of the wrong type, refused with a one-line
    reason (at start-up: no bag created); on set, the node goes on with its limits; a good set applies."""
    from rclpy.parameter import Parameter

    from par4_ros.bag.split import MIN_BAGFILE_SIZE
    from par4_ros.config import ConfigError

    with pytest.raises(ConfigError, match="max_bag_size 100 bytes must be 0"):
        _recorder(tmp_path, "/badsplit", max_bag_size=100)
    assert not (tmp_path / "bag").exists()
    recorder = _recorder(tmp_path, "/setsplit", max_bag_duration=0)
    try:
        for name, value in (("max_bag_size", 1000), ("max_bag_size", -1), ("max_bag_duration", -5),
                            ("max_bag_duration", 2.5), ("max_bag_duration", 10 ** 12)):
            (result,) = recorder.set_parameters([Parameter(name, value=value)])
            assert not result.successful and "\n" not in result.reason, (name, value)
            # rclpy's own type check (before the node's) names the type, not the parameter
            assert name in result.reason or "expected 'Type.INTEGER'" in result.reason, result.reason
        assert (recorder._writer.writer.max_bagfile_duration_ns, recorder._writer.writer.max_bagfile_size) == (0, 0)
        results = recorder.set_parameters([Parameter("max_bag_size", value=MIN_BAGFILE_SIZE),
                                           Parameter("max_bag_duration", value=60)])
        assert all(result.successful for result in results)
        assert (recorder._writer.writer.max_bagfile_duration_ns, recorder._writer.writer.max_bagfile_size) == \
            (60_000_000_000, MIN_BAGFILE_SIZE)
    finally:
        recorder.close()


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_run_leaves_a_valid_bag(ros, executor, tmp_path, stop_signal):
    """SIGINT / SIGTERM while messages flow: the recorder exits 0 and closes the bag with what it
    received after its last periodic flush too. The signal comes 1 s after a flush that has shown
    joint_states in metadata.yaml, well before the next one (flush_interval 2 s), so a recorder
    that dropped what it held at the signal would lose every message of that second."""
    from sensor_msgs.msg import JointState

    namespace = f"/sig{os.getpid()}_{int(stop_signal)}"
    topic = f"{namespace}/joint_states"
    bag_path = tmp_path / "bag"
    process = _start_recorder(namespace, bag_path, "flush_interval:=2.0")
    try:
        node = ros.create_node("signal_test_publisher", namespace=namespace)
        executor.add_node(node)
        publisher = node.create_publisher(JointState, "joint_states", 100)
        _wait_until(lambda: publisher.get_subscription_count() > 0, timeout=30, what="recorder subscription")
        published, seen_at = 0, None
        deadline = time.monotonic() + 60.0
        # Publish until the recorder has written joint_states (its side of the match can take a
        # while on a loaded machine), then 1 s more: mid-run, messages flow when the signal comes.
        while seen_at is None or time.monotonic() < seen_at + 1.0:
            if time.monotonic() > deadline:
                raise TimeoutError("the recorder flushed no joint_states in 60 s")
            publisher.publish(JointState(name=["joint_0", "joint_1", "joint_2", "joint_3"],
                                         position=[float(published)] * 4))
            published += 1
            if seen_at is None and published % 20 == 0 and _flushed_counts(bag_path).get(topic, 0) > 0:
                seen_at, first_after = time.monotonic(), published
            time.sleep(0.001)
        process.send_signal(stop_signal)
        _, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr
    with BagReader(bag_path) as bag:
        counts = {t.name: t.message_count for t in bag.topics()}
        positions = [m.message.position[0] for m in bag.messages([topic])]
        assert not bag.truncated   # read to its end: closed, footer written
    recorded = counts[topic]
    assert recorded == len(positions) > 0
    # Nothing lost in between: only messages sent before DDS had matched both ends (the publisher
    # sees the match first), or after the signal, may be missing.
    assert positions == [positions[0] + i for i in range(recorded)]
    # The last second (after the flush that showed joint_states): in the bag, not lost at the signal.
    after = [p for p in positions if p >= first_after]
    assert len(after) > 0.25 * (published - first_after), (len(after), published, first_after)
    assert set(counts) >= {f"{namespace}/{t}" for t in ("cycle_events", "joint_trajectory", "tcp_pose")}
    info = yaml.safe_load((bag_path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == sum(counts.values())


def test_replayed_run_recorded_by_the_node_analyses_like_the_original(ros, executor, tmp_path):
    """A synthetic run (written with rosbags) published as raw CDR through rclpy, recorded by the
    node, then analysed: the figures equal those of the original bag."""
    from rosbags.highlevel import AnyReader
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from par4_ros.analysis import analyze_bag
    from par4_ros.kinematics import Par4Kinematics
    from par4_ros.model import Par4Model
    from par4_ros.nodes.cycle_recorder_node import message_class
    from synthetic_run import write_run

    original = tmp_path / "original"
    write_run(original, Par4Kinematics(Par4Model.load()), cycles=2, delay=0.003, bump=0.001, namespace="/src")
    namespace = f"/replay{os.getpid()}"
    recorder = _recorder(tmp_path, namespace)
    executor.add_node(recorder)
    node = ros.create_node("replay_publisher", namespace=namespace)
    executor.add_node(node)
    publishers = {}
    with AnyReader([original]) as reader:
        for connection in reader.connections:
            relative = connection.topic.rsplit("/", 1)[1]
            publishers[connection.topic] = node.create_publisher(
                message_class(connection.msgtype), relative,
                QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
        raw = [(connection.topic, bytes(data)) for connection, _, data in reader.messages()]
    _wait_until(lambda: all(r.subscription is not None and r.subscription.get_publisher_count() > 0
                            for name, r in recorder._recordings.items()
                            if name.rsplit("/", 1)[1] in ("joint_states", "joint_trajectory", "cycle_events")),
                what="recorder matched the replay publishers")
    for index, (topic, data) in enumerate(raw):
        publishers[topic].publish(data)          # rclpy publishes serialized bytes as they are
        if index % 200 == 0:
            time.sleep(0.01)
    expected = {f"{namespace}/{t.rsplit('/', 1)[1]}": sum(1 for name, _ in raw if name == t) for t in publishers}
    _wait_until(lambda: all(recorder.message_counts()[k] >= v for k, v in expected.items()), what="replay recorded")
    recorder.close()

    ours, theirs = analyze_bag(recorder.bag_path), analyze_bag(original)
    assert ours.namespace == namespace
    assert len(ours.cycles) == len(theirs.cycles) == 2
    for a, b in zip(ours.cycles, theirs.cycles):
        assert a.row() == pytest.approx(b.row(), nan_ok=True)
