"""Split bags (max_bagfile_duration / max_bagfile_size): one recording in many self-contained MCAP
files, checked against the unsplit recording and with independent readers (mcap, mcap_ros2, rosbags)."""
import gc
import random
import shutil

import pytest
import yaml

from par4_ros.bag import BagError, BagReader, BagWriter, qos_profile
from par4_ros.bag.split import MIN_BAGFILE_SIZE

SECOND = 1_000_000_000
TOPICS = (("/par4/joint_states", "sensor_msgs/msg/JointState"),
          ("/par4/cycle_events", "par4_msgs/msg/CycleEvent"),
          ("/par4/playback_time", "std_msgs/msg/Float64"))


def _recording(seconds=12.0, seed=7):
    """(topic index, log time, CDR bytes) of a recording: three topics at their own rates, random
    payload sizes (independent bytes per message), log times shared by several messages now and then."""
    from par4_msgs.msg import CycleEvent
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    rng = random.Random(seed)
    out, t = [], 1_000 * SECOND
    end = t + int(seconds * SECOND)
    index = 0
    while t < end:
        state = JointState(name=[f"joint_{j}" for j in range(rng.randint(1, 6))],
                           position=[rng.uniform(-3, 3) for _ in range(4)])
        out.append((0, t, serialize_message(state)))
        if index % 50 == 0:
            out.append((1, t, serialize_message(CycleEvent(cycle_index=index, planned_duration=rng.random()))))
        if index % 3 == 0:
            out.append((2, t + 1, b"\x00\x01\x00\x00" + rng.randbytes(8)))
        index += 1
        t += rng.choice((1, 2, 3)) * 1_000_000
    return out


def _write(path, recording, flush_every=250, **limits):
    """The recording into a bag, flushed every flush_every messages (the recorder's flush_interval)."""
    writer = BagWriter(path, chunk_size=16 * 1024, **limits).open()
    channels = [writer.add_topic(name, type_name, [qos_profile(depth=9)]) for name, type_name in TOPICS]
    for count, (topic, log_time, data) in enumerate(recording, 1):
        writer.write(channels[topic], log_time, data)
        if count % flush_every == 0:
            writer.flush()
    return writer


def _read(path):
    with BagReader(path) as bag:
        return [(m.topic, m.log_time_ns, bytes(m.raw)) for m in bag.messages()]


def _independent_read(bag):
    """Every message of every storage file listed in metadata.yaml, file after file, by the mcap
    library's own reader (CRCs checked, summary of each file used)."""
    from mcap.reader import make_reader

    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    out = []
    for name in info["relative_file_paths"]:
        with open(bag / name, "rb") as stream:
            reader = make_reader(stream, validate_crcs=True)
            out += [(channel.topic, message.log_time, message.data)
                    for _, channel, message in reader.iter_messages(log_time_order=True)]
    return out


def _expected(recording):
    return [(TOPICS[topic][0], log_time, data) for topic, log_time, data in recording]


@pytest.mark.parametrize("limits", [{"max_bagfile_duration_ns": 2 * SECOND},
                                    {"max_bagfile_size": MIN_BAGFILE_SIZE},
                                    {"max_bagfile_duration_ns": 3 * SECOND, "max_bagfile_size": 200_000}],
                         ids=["duration", "size", "both"])
def test_split_bag_reads_back_as_the_unsplit_recording(tmp_path, limits):
    recording = _recording()
    _write(tmp_path / "whole", recording).close()
    split = _write(tmp_path / "split", recording, **limits)
    split.close()
    expected = _expected(recording)
    info = yaml.safe_load((tmp_path / "split" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    names = info["relative_file_paths"]
    assert len(names) >= 3 and names == [f"split_{i}.mcap" for i in range(len(names))]
    assert sorted(p.name for p in (tmp_path / "split").glob("*.mcap")) == sorted(names)
    # Message for message: our reader on the split and on the unsplit bag, and mcap's reader file by
    # file, all give the recording (topics, log times, bytes) in order, nothing lost, nothing twice.
    assert _read(tmp_path / "whole") == expected
    assert _read(tmp_path / "split") == expected
    assert _independent_read(tmp_path / "split") == expected
    assert info["message_count"] == len(expected) == sum(entry["message_count"] for entry in info["files"])

    # Per file: metadata.yaml's entry is what the file's own summary says, files follow each other in
    # time, each spans less than the duration limit, and each one's size is within the size limit
    # plus a chunk (chunk_size 16 KiB, compressed less) and its summary.
    from mcap.reader import make_reader

    previous_end = -1
    for entry, name in zip(info["files"], names):
        with open(tmp_path / "split" / name, "rb") as stream:
            statistics = make_reader(stream).get_summary().statistics
        start = entry["starting_time"]["nanoseconds_since_epoch"]
        assert entry["path"] == name
        assert (start, start + entry["duration"]["nanoseconds"], entry["message_count"]) == \
            (statistics.message_start_time, statistics.message_end_time, statistics.message_count)
        assert start >= previous_end
        previous_end = statistics.message_end_time
        if "max_bagfile_duration_ns" in limits:
            assert entry["duration"]["nanoseconds"] < limits["max_bagfile_duration_ns"]
        if "max_bagfile_size" in limits:
            assert (tmp_path / "split" / name).stat().st_size <= limits["max_bagfile_size"] + 16 * 1024 + 32 * 1024
    with BagReader(tmp_path / "split") as bag:
        files = bag.files()
    assert [(f.path.name, f.start_ns, f.end_ns - f.start_ns, f.message_count, f.finished) for f in files] == \
        [(e["path"], e["starting_time"]["nanoseconds_since_epoch"], e["duration"]["nanoseconds"], e["message_count"],
          True) for e in info["files"]]
    assert split.files_split == len(names) - 1


def test_each_file_of_a_split_bag_stands_alone(tmp_path):
    """Every file has the schemas (full definitions) and channels of every topic, its own summary,
    chunk index and rosbag2 record: mcap_ros2 decodes each file alone; rosbags reads the whole bag."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    recording = _recording(seconds=6.0)
    _write(tmp_path / "split", recording, max_bagfile_duration_ns=2 * SECOND).close()
    bag = tmp_path / "split"
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    decoded_events = []
    for name in info["relative_file_paths"]:
        with open(bag / name, "rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()], validate_crcs=True)
            summary = reader.get_summary()
            assert reader.get_header().profile == "ros2"
            assert sorted((c.topic, summary.schemas[c.schema_id].name) for c in summary.channels.values()) == \
                sorted(TOPICS)
            assert summary.chunk_indexes and summary.statistics.chunk_count == len(summary.chunk_indexes)
            for channel in summary.channels.values():
                assert yaml.safe_load(channel.metadata["offered_qos_profiles"])[0]["depth"] == 9
            decoded_events += [m.cycle_index for _, c, _, m in reader.iter_decoded_messages(topics=[TOPICS[1][0]])]
            (record,) = [r for r in reader.iter_metadata() if r.name == "rosbag2"]
            assert yaml.safe_load(record.metadata["serialized_metadata"])["version"] == 9
    assert len(info["relative_file_paths"]) == 3
    assert decoded_events == list(range(0, decoded_events[-1] + 1, 50)) and len(decoded_events) > 10
    with AnyReader([bag]) as reader:
        theirs = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
    assert sorted(theirs) == sorted(_expected(recording))


def _live_chunk_indexes() -> int:
    from mcap.records import ChunkIndex

    gc.collect()
    # type(), not isinstance(): isinstance asks an object's __class__, and some objects other tests leave
    # alive raise on any attribute (canopen's _UninitializedNetwork)
    return sum(1 for item in gc.get_objects() if type(item) is ChunkIndex)


def test_the_writers_chunk_index_memory_is_bounded_by_the_split(tmp_path):
    """One chunk per flush, as the recorder flushes every flush_interval: unsplit, the MCAP writer
    keeps every chunk's index record (and its per-channel offsets) until the file closes; split
    every 20 s of log time, at most a file's worth is alive, however long the recording."""
    payload = b"\x00\x01\x00\x00" + bytes(8)
    writers = {"whole": BagWriter(tmp_path / "whole", compression="none").open(),
               "split": BagWriter(tmp_path / "split", compression="none",
                                  max_bagfile_duration_ns=20 * SECOND).open()}
    alive = {}
    for name, writer in writers.items():
        channel = writer.add_topic("/x", "std_msgs/msg/Float64")
        baseline = _live_chunk_indexes()
        counts = []
        for second in range(600):     # ten minutes, one flushed chunk a second
            writer.write(channel, (1_000 + second) * SECOND, payload)
            writer.flush()
            if second in (199, 399, 599):
                counts.append(_live_chunk_indexes() - baseline)
        alive[name] = counts
        writer.close()
    assert alive["whole"] == [200, 400, 600]       # the growth the soak saw: one index per flush
    assert all(0 < count <= 20 for count in alive["split"]), alive
    assert writers["split"].file_count == 30


def test_a_split_bag_whose_writer_died_is_read_up_to_the_last_flush(tmp_path):
    """Killed mid-file (a copy of the bag while the writer runs): the finished files, then the last
    one up to its last complete chunk; without metadata.yaml the files are taken in index order
    (bag_10 after bag_9); a file started after the last metadata.yaml is read too."""
    recording = _recording(seconds=12.5)
    writer = _write(tmp_path / "live", recording, flush_every=100, max_bagfile_duration_ns=1 * SECOND)
    writer.flush()
    flushed = writer.message_count
    extra = [(0, recording[-1][1] + 1_000_000 * (i + 1), recording[0][2]) for i in range(30)]
    for topic, log_time, data in extra:   # after the last flush, in the chunk being built: lost in a crash
        writer.write(writer._topic_keys[TOPICS[topic]], log_time, data)
    snapshot = tmp_path / "snapshot"
    shutil.copytree(tmp_path / "live", snapshot)
    writer.close()
    expected = _expected(recording)[:flushed]
    with BagReader(snapshot) as bag:
        assert [(m.topic, m.log_time_ns, bytes(m.raw)) for m in bag.messages()] == expected
        assert bag.truncated and bag.truncated.startswith("live_12.mcap")
        files = bag.files()
        counts = {t.name: t.message_count for t in bag.topics()}   # metadata.yaml of the last flush
    assert len(files) == 13 and [f.finished for f in files] == [True] * 12 + [False]
    assert sum(f.message_count for f in files) == flushed
    assert files[-1].end_ns == expected[-1][1] and files[-1].start_ns > files[-2].end_ns
    assert sum(counts.values()) == flushed

    # metadata.yaml gone: the directory alone, its files in index order.
    (snapshot / "metadata.yaml").unlink()
    assert _read(snapshot) == expected
    # metadata.yaml from before the last file began (killed between the file's start and the rewrite).
    info = yaml.safe_load((tmp_path / "live" / "metadata.yaml").read_text())
    listed = info["rosbag2_bagfile_information"]
    listed["relative_file_paths"] = listed["relative_file_paths"][:12]
    listed["files"] = listed["files"][:12]
    (snapshot / "metadata.yaml").write_text(yaml.safe_dump(info))
    assert _read(snapshot) == expected


def test_bad_split_limits_are_refused(tmp_path):
    for limits, match in (({"max_bagfile_size": 100}, "max_bag_size 100 bytes must be 0"),
                          ({"max_bagfile_size": -1}, "max_bag_size"),
                          ({"max_bagfile_duration_ns": -SECOND}, "max_bag_duration"),
                          ({"max_bagfile_duration_ns": 400 * 24 * 3600 * SECOND}, "max_bag_duration")):
        with pytest.raises(BagError, match=match):
            BagWriter(tmp_path / "never", **limits)
    assert not (tmp_path / "never").exists()
    writer = BagWriter(tmp_path / "b").open()
    with pytest.raises(BagError, match="max_bag_size"):
        writer.set_split_limits(0, MIN_BAGFILE_SIZE - 1)
    assert (writer.max_bagfile_duration_ns, writer.max_bagfile_size) == (0, 0)   # unchanged
    writer.close()
