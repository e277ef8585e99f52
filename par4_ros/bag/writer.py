"""Write rosbag2 bags in MCAP storage, laid out as Jazzy's `ros2 bag record` writes them (no ROS).

A bag is a directory holding `<name>_0.mcap` and `metadata.yaml` (rosbag2 metadata version 9,
ros_distro jazzy); with a split limit (max_bagfile_duration_ns, max_bagfile_size: par4_ros.bag.split)
it holds `<name>_0.mcap`, `<name>_1.mcap`, ..., each file self-contained (its schemas and channels
written again, its own summary and chunk index) and listed in metadata.yaml. The MCAP file uses the
`ros2` profile, one `ros2msg` schema per type with the full definition embedded (so ros2 bag,
Foxglove, PlotJuggler and mcap's own readers decode par4_msgs types without the package installed),
channel metadata `offered_qos_profiles` and `topic_type_hash`, and a `rosbag2` metadata record
carrying the serialized bag metadata, as rosbag2_storage_mcap does. The MCAP records themselves are
written by the `mcap` library.

metadata.yaml is written when the bag opens and again at every flush, so a recorder that is killed
(SIGKILL, power loss) leaves a bag whose metadata and MCAP data hold everything up to the last flush;
par4_ros.bag.BagReader reads such an MCAP file (no summary, no footer) up to its last complete chunk.

Log times never go backwards within a file (strict readers, `mcap doctor --strict-message-order`):
QueuedBagWriter puts messages in log-time order within a reorder window, and a message that arrives
later than that is written with the last log time written (its publish time keeps the original).
Topics' `offered_qos_profiles` can be completed after the channel exists (set_offered_qos): the
metadata (metadata.yaml and the rosbag2 record at close) carries every publisher seen.

`BagWriter` is single-threaded; `QueuedBagWriter` puts it on a thread of its own behind a queue, so
that ROS callbacks only append (data, timestamps) and never wait for the disk.
"""
from __future__ import annotations

import collections
import heapq
import importlib.metadata
import math
import os
import pathlib
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import yaml
from mcap.writer import CompressionType, Writer as McapWriter

from .errors import BagError
from .msgdefs import normalize_type_name, type_info
from .split import CountingStream, check_split_limits, storage_name

METADATA_VERSION = 9          # what Jazzy's rosbag2 writes
ROS_DISTRO = "jazzy"
DEFAULT_CHUNK_SIZE = 768 * 1024   # rosbag2_storage_mcap's default chunk size
INFINITE_DURATION = {"sec": 9223372036, "nsec": 854775807}  # RMW_DURATION_INFINITE as rosbag2 writes it
COMPRESSION = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}
_HISTORY = ("system_default", "keep_last", "keep_all", "unknown")
_RELIABILITY = ("system_default", "reliable", "best_effort", "unknown", "best_available")
_DURABILITY = ("system_default", "transient_local", "volatile", "unknown", "best_available")
_LIVELINESS = ("system_default", "automatic", "manual_by_node", "manual_by_topic", "unknown",
               "best_available")


def _duration(nanoseconds: int | None) -> dict[str, int]:
    if nanoseconds is None or nanoseconds < 0 or nanoseconds >= 9223372036854775807:
        return dict(INFINITE_DURATION)
    return {"sec": int(nanoseconds // 1_000_000_000), "nsec": int(nanoseconds % 1_000_000_000)}


def qos_profile(history: str = "keep_last", depth: int = 10, reliability: str = "reliable",
                durability: str = "volatile", deadline_ns: int | None = None,
                lifespan_ns: int | None = None, liveliness: str = "automatic",
                liveliness_lease_duration_ns: int | None = None,
                avoid_ros_namespace_conventions: bool = False) -> dict[str, Any]:
    """One offered QoS profile in rosbag2's version-9 form (None or negative durations = infinite)."""
    for value, allowed, name in ((history, _HISTORY, "history"), (reliability, _RELIABILITY, "reliability"),
                                 (durability, _DURABILITY, "durability"), (liveliness, _LIVELINESS, "liveliness")):
        if value not in allowed:
            raise BagError(f"QoS {name} {value!r} is not one of {', '.join(allowed)}")
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": _duration(deadline_ns),
        "lifespan": _duration(lifespan_ns),
        "liveliness": liveliness,
        "liveliness_lease_duration": _duration(liveliness_lease_duration_ns),
        "avoid_ros_namespace_conventions": bool(avoid_ros_namespace_conventions),
    }


@dataclass
class _Topic:
    channel_id: int       # the bag's id for the topic (what add_topic returned), the same in every file
    name: str
    type_name: str
    type_hash: str
    offered_qos_profiles: list[dict[str, Any]]
    definition: str
    serialization_format: str = "cdr"
    message_count: int = 0


@dataclass
class BagWriter:
    """A rosbag2 MCAP bag being written; use as a context manager or call open() and close()."""

    path: pathlib.Path | str
    compression: str = "zstd"
    chunk_size: int = DEFAULT_CHUNK_SIZE
    custom_data: Mapping[str, str] = field(default_factory=dict)
    max_bagfile_duration_ns: int = 0   # a new storage file before a message this much later than the file's first
    max_bagfile_size: int = 0          # a new storage file once this many bytes of the current one are on the disk

    def __post_init__(self) -> None:
        self.path = pathlib.Path(self.path)
        if self.compression not in COMPRESSION:
            raise BagError(f"compression {self.compression!r} is not one of {', '.join(COMPRESSION)}")
        if not 1024 <= int(self.chunk_size) <= 1 << 30:
            raise BagError(f"chunk_size {self.chunk_size} must be within 1 KiB..1 GiB")
        self.set_split_limits(self.max_bagfile_duration_ns, self.max_bagfile_size)
        self.storage_path = self.path / storage_name(self.path.name, 0)
        self._stream: CountingStream | None = None
        self._mcap: McapWriter | None = None
        self._schemas: dict[str, int] = {}      # type -> schema id in the current file
        self._file_channels: dict[int, int] = {}   # bag channel id -> channel id in the current file
        self._finished_files: list[dict[str, Any]] = []   # `files` entries of the files before the current one
        self._file_start_ns: int | None = None
        self._file_end_ns = 0
        self._file_messages = 0
        self._topics: dict[int, _Topic] = {}
        self._topic_keys: dict[tuple[str, str], int] = {}
        self._declared: dict[tuple[str, str], list[dict[str, Any]]] = {}   # topics without a channel yet
        self._start_ns: int | None = None
        self._end_ns = 0
        self._last_log_ns = 0
        self._message_count = 0
        self.late_log_times = 0   # messages written with the last log time because theirs was earlier
        self.files_split = 0      # storage files finished because of a split limit
        self.closed = False

    # -- lifecycle -----------------------------------------------------------------------------
    def open(self) -> "BagWriter":
        if self._mcap is not None or self.closed:
            raise BagError(f"bag {self.path} was already opened")
        if self.path.exists():
            raise BagError(f"bag {self.path} exists already; choose a new name (bags are never overwritten)")
        try:
            self.path.mkdir(parents=True)
        except OSError as error:
            raise BagError(f"cannot create bag {self.path}: {error.strerror or error}") from error
        self._open_file(self.storage_path)
        self.write_metadata()   # a bag from the start: readable even if the recorder never closes it
        return self

    def _open_file(self, path: pathlib.Path) -> None:
        """Start a storage file: header, then the schema and channel of every topic the bag has (so
        the file is read on its own, as rosbag2 writes every topic into each file of a split bag)."""
        try:
            stream = open(path, "xb")
        except OSError as error:
            raise BagError(f"cannot create {path}: {error.strerror or error}") from error
        self.storage_path = path
        self._stream = CountingStream(stream)
        self._mcap = McapWriter(self._stream, chunk_size=int(self.chunk_size),
                                compression=COMPRESSION[self.compression])
        self._mcap.start(profile="ros2", library=_library_name())
        self._schemas, self._file_channels = {}, {}
        self._file_start_ns, self._file_end_ns, self._file_messages = None, 0, 0
        for topic in self._topics.values():   # in channel id order
            self._register(topic)

    def _register(self, topic: _Topic) -> None:
        """The topic's schema (once per file) and channel in the current file."""
        mcap = self._mcap
        if topic.type_name not in self._schemas:
            self._schemas[topic.type_name] = mcap.register_schema(topic.type_name, "ros2msg",
                                                                  topic.definition.encode("utf-8"))
        profiles = topic.offered_qos_profiles
        self._file_channels[topic.channel_id] = mcap.register_channel(
            topic.name, topic.serialization_format, self._schemas[topic.type_name],
            {"offered_qos_profiles": _dump_yaml(profiles).strip() if profiles else "",
             "topic_type_hash": topic.type_hash})

    def set_split_limits(self, max_bagfile_duration_ns: int, max_bagfile_size: int) -> None:
        """Change the split limits (0: none); they apply from the next message on, to the current file too."""
        check_split_limits(int(max_bagfile_duration_ns) / 1e9, int(max_bagfile_size))
        self.max_bagfile_duration_ns = int(max_bagfile_duration_ns)
        self.max_bagfile_size = int(max_bagfile_size)

    def __enter__(self) -> "BagWriter":
        return self.open()

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._mcap is not None

    # -- topics and messages -------------------------------------------------------------------
    def add_topic(self, name: str, type_name: str, offered_qos_profiles: Iterable[Mapping[str, Any]] = (),
                  definition: str | None = None, type_hash: str | None = None,
                  serialization_format: str = "cdr") -> int:
        """Register a topic and return its channel id (definition and hash default to the installed type's)."""
        self._require_open()
        if not name or not name.startswith("/"):
            raise BagError(f"topic name {name!r} must be absolute (start with '/')")
        type_name = normalize_type_name(type_name)
        key = (name, type_name)
        if key in self._topic_keys:
            return self._topic_keys[key]
        if definition is None or type_hash is None:
            info = type_info(type_name)
            definition = info.definition if definition is None else definition
            type_hash = info.type_hash if type_hash is None else type_hash
        profiles = [dict(profile) for profile in offered_qos_profiles] or self._declared.get(key, [])
        self._declared.pop(key, None)
        channel_id = len(self._topics) + 1
        topic = _Topic(channel_id, name, type_name, type_hash, profiles, definition, serialization_format)
        self._register(topic)
        self._topics[channel_id] = topic
        self._topic_keys[key] = channel_id
        return channel_id

    def write(self, channel_id: int, log_time_ns: int, data: bytes | bytearray | memoryview,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized (CDR) message; log_time is the receive time, as rosbag2 records it."""
        mcap = self._require_open()
        topic = self._topics.get(channel_id)
        if topic is None:
            raise BagError(f"unknown channel id {channel_id} in bag {self.path}")
        received = int(log_time_ns)
        if received < 0:
            raise BagError(f"negative timestamp {received} on {topic.name}")
        log_time_ns = received
        if received < self._last_log_ns:   # never backwards within the bag, from one file to the next too
            log_time_ns = self._last_log_ns
            self.late_log_times += 1
        self._last_log_ns = log_time_ns
        if self._file_messages and self._split_due(log_time_ns):
            self._next_file()
            mcap = self._mcap
        mcap.add_message(self._file_channels[channel_id], log_time=log_time_ns, data=bytes(data),
                         publish_time=received if publish_time_ns is None else int(publish_time_ns),
                         sequence=topic.message_count)
        topic.message_count += 1
        self._message_count += 1
        if self._start_ns is None:
            self._start_ns = log_time_ns
        self._end_ns = log_time_ns
        if self._file_start_ns is None:
            self._file_start_ns = log_time_ns
        self._file_end_ns = log_time_ns
        self._file_messages += 1

    def _split_due(self, log_time_ns: int) -> bool:
        """The current file is full: this message would take its span to the duration limit, or its
        finished chunks on the disk have reached the size limit (what a chunk holds is counted once
        the chunk is written, so a file exceeds the size limit by at most a chunk and its summary)."""
        duration, size = self.max_bagfile_duration_ns, self.max_bagfile_size
        return bool((duration and log_time_ns - self._file_start_ns >= duration)
                    or (size and self._stream.written >= size))

    def _next_file(self) -> None:
        """Finish the current storage file (last chunk, chunk index, summary, footer: its indexes are
        then off the memory) and start the next one; metadata.yaml lists both before a message goes
        into the new file."""
        self._finish_file()
        self._open_file(self.path / storage_name(self.path.name, len(self._finished_files)))
        self.write_metadata()
        self.files_split += 1

    def flush(self) -> None:
        """Finish the current chunk, push it to the disk and update metadata.yaml (bounds what a
        crash could lose)."""
        mcap = self._require_open()
        mcap.flush()
        self._stream.flush()
        try:
            os.fsync(self._stream.fileno())
        except OSError:
            pass
        self.write_metadata()

    @property
    def file_count(self) -> int:
        """Storage files of the bag so far, the one being written included."""
        return len(self._finished_files) + (1 if self._mcap is not None else 0)

    def set_offered_qos(self, channel_id: int, offered_qos_profiles: Iterable[Mapping[str, Any]]) -> None:
        """Complete a topic's offered QoS profiles (publishers that appeared after the channel was
        written); they go to metadata.yaml and to the rosbag2 record at close."""
        topic = self._topics.get(channel_id)
        if topic is None:
            raise BagError(f"unknown channel id {channel_id} in bag {self.path}")
        topic.offered_qos_profiles = [dict(profile) for profile in offered_qos_profiles]

    def declare_topic(self, name: str, type_name: str, offered_qos_profiles: Iterable[Mapping[str, Any]] = ()) -> None:
        """A topic being recorded that has no message yet: listed in the metadata (0 messages), its
        channel created by its first add_topic, or at close. Called again, it updates the profiles."""
        key = (name, normalize_type_name(type_name))
        profiles = [dict(profile) for profile in offered_qos_profiles]
        if key in self._topic_keys:
            self.set_offered_qos(self._topic_keys[key], profiles)
        else:
            self._declared[key] = profiles

    def offered_qos(self, channel_id: int) -> list[dict[str, Any]]:
        return list(self._topics[channel_id].offered_qos_profiles)

    def write_metadata(self) -> None:
        """metadata.yaml as of now (atomic replace)."""
        try:
            temporary = self.path / "metadata.yaml.tmp"
            temporary.write_text(_dump_yaml({"rosbag2_bagfile_information": self.metadata()}), encoding="utf-8")
            temporary.replace(self.path / "metadata.yaml")
        except OSError as error:
            raise BagError(f"cannot write {self.path / 'metadata.yaml'}: {error.strerror or error}") from error

    @property
    def message_count(self) -> int:
        return self._message_count

    def topic_counts(self) -> dict[str, int]:
        return {topic.name: topic.message_count for topic in self._topics.values()}

    def metadata(self) -> dict[str, Any]:
        """The rosbag2_bagfile_information mapping, in Jazzy's key order."""
        start = self._start_ns or 0
        duration = max(0, self._end_ns - start) if self._message_count else 0
        files = list(self._finished_files)
        if self._mcap is not None:
            files.append(self._file_information())
        return {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self._message_count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic.name, "type": topic.type_name,
                                    "serialization_format": topic.serialization_format,
                                    "offered_qos_profiles": topic.offered_qos_profiles,
                                    "type_description_hash": topic.type_hash},
                 "message_count": topic.message_count}
                for topic in self._topics.values()] + [
                {"topic_metadata": {"name": name, "type": type_name, "serialization_format": "cdr",
                                    "offered_qos_profiles": profiles,
                                    "type_description_hash": type_info(type_name).type_hash},
                 "message_count": 0}
                for (name, type_name), profiles in self._declared.items()],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [entry["path"] for entry in files],
            "files": files,
            "custom_data": dict(self.custom_data) or None,
            "ros_distro": ROS_DISTRO,
        }

    def _file_information(self) -> dict[str, Any]:
        """The current file's `files` entry of metadata.yaml."""
        start = self._file_start_ns or 0
        return {"path": self.storage_path.name, "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": max(0, self._file_end_ns - start) if self._file_messages else 0},
                "message_count": self._file_messages}

    def _finish_file(self) -> None:
        """The current file's rosbag2 record (the bag's metadata as of now), summary and footer, on the
        disk; the MCAP writer and what it kept for the summary are let go."""
        for (name, type_name), profiles in list(self._declared.items()):   # recorded, but no message came
            self.add_topic(name, type_name, profiles)
        information = self.metadata()
        mcap, stream = self._mcap, self._stream
        self._mcap = None
        self._finished_files.append(self._file_information())
        try:
            mcap.add_metadata("rosbag2", {"serialized_metadata": _dump_yaml(information),
                                          "ROS_DISTRO": ROS_DISTRO})
            mcap.finish()
            stream.flush()
            os.fsync(stream.fileno())
            stream.close()
        except OSError as error:
            raise BagError(f"cannot finish {self.storage_path}: {error.strerror or error}") from error

    def close(self) -> None:
        """Write the MCAP summary and footer, then metadata.yaml (atomically). Safe to call twice."""
        if self._mcap is None:
            return
        try:
            self._finish_file()
            self.write_metadata()
        finally:
            self.closed = True

    def _require_open(self) -> McapWriter:
        if self._mcap is None:
            raise BagError(f"bag {self.path} is not open")
        return self._mcap


class QueuedBagWriter:
    """A BagWriter on a writer thread of its own: submit() only appends to a bounded queue.

    Messages beyond max_queue (the disk or the GIL fell behind for too long) are counted in
    `dropped` instead of blocking the caller; those offered after close() began, in `late`.
    The writer thread holds messages for reorder_window seconds of log time and writes them in
    log-time order. close() drains the queue, then closes the bag. A crash loses at most the last
    flush_interval + reorder_window.
    """

    def __init__(self, writer: BagWriter, max_queue: int = 100_000, flush_interval: float = 1.0,
                 reorder_window: float = 0.25) -> None:
        if max_queue < 1:
            raise BagError("max_queue must be at least 1")
        if not flush_interval > 0:
            raise BagError("flush_interval must be positive")
        if not 0 <= reorder_window <= 60:
            raise BagError("reorder_window must be within 0..60 s")
        self.writer = writer
        self.max_queue = int(max_queue)
        self.flush_interval = float(flush_interval)
        self.reorder_window = float(reorder_window)
        self._held: list = []     # (log time, order, channel, data, publish time): the reorder heap
        self._order = 0
        self._newest = 0
        self.dropped = 0      # refused while recording: queue full or writer failed
        self.late = 0         # refused because close() had begun
        self.submitted = 0
        self.error: BaseException | None = None
        self._queue: collections.deque = collections.deque()
        self._lock = threading.Lock()          # guards the BagWriter (writer thread vs add_topic/close)
        self._wake = threading.Event()
        self._stopping = False
        if not writer.is_open:
            writer.open()
        self._thread = threading.Thread(target=self._run, name="bag_writer", daemon=True)
        self._thread.start()

    def add_topic(self, *args, **kwargs) -> int:
        with self._lock:
            return self.writer.add_topic(*args, **kwargs)

    def set_offered_qos(self, channel_id: int, profiles) -> None:
        with self._lock:
            self.writer.set_offered_qos(channel_id, profiles)

    def declare_topic(self, name: str, type_name: str, profiles=()) -> None:
        with self._lock:
            self.writer.declare_topic(name, type_name, profiles)

    def set_split_limits(self, max_bagfile_duration_ns: int, max_bagfile_size: int) -> None:
        with self._lock:
            self.writer.set_split_limits(max_bagfile_duration_ns, max_bagfile_size)

    def submit(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> bool:
        """Queue one message; False if it was dropped (queue full, writer failed or closing)."""
        if self._stopping:
            self.late += 1   # arrived while the bag is being closed: not a loss of the recording
            return False
        if self.error is not None or len(self._queue) >= self.max_queue:
            self.dropped += 1
            return False
        self._queue.append((channel_id, log_time_ns, data, publish_time_ns))
        self.submitted += 1
        if len(self._queue) == 1:
            self._wake.set()
        return True

    @property
    def pending(self) -> int:
        return len(self._queue) + len(self._held)

    def _drain(self, everything: bool = False) -> None:
        queue, held, write = self._queue, self._held, self.writer.write
        with self._lock:
            while queue:
                channel_id, log_time_ns, data, publish_time_ns = queue.popleft()
                log_time_ns = int(log_time_ns)
                self._newest = max(self._newest, log_time_ns)
                heapq.heappush(held, (log_time_ns, self._order, channel_id, data, publish_time_ns))
                self._order += 1
            # Held until reorder_window of newer messages has come in, or of wall time has passed
            # (log times are receive times on the wall clock), so an idle topic is not held back.
            horizon = math.inf if everything else \
                max(self._newest, time.time_ns()) - int(self.reorder_window * 1e9)
            while held and held[0][0] <= horizon:
                log_time_ns, _, channel_id, data, publish_time_ns = heapq.heappop(held)
                write(channel_id, log_time_ns, data, publish_time_ns)

    def _run(self) -> None:
        last_flush = time.monotonic()
        try:
            while not self._stopping:
                self._wake.wait(timeout=0.05)
                self._wake.clear()
                self._drain()
                if time.monotonic() - last_flush >= self.flush_interval:
                    with self._lock:
                        self.writer.flush()
                    last_flush = time.monotonic()
            self._drain(everything=True)
        except BaseException as error:  # noqa: BLE001 (kept and re-raised by close)
            self.error = error

    def close(self, timeout: float = 30.0) -> None:
        """Write everything queued, then close the bag (summary, footer, metadata.yaml)."""
        if self._stopping and not self._thread.is_alive() and self.writer.closed:
            return
        self._stopping = True
        self._wake.set()
        self._thread.join(timeout=timeout)
        with self._lock:
            self.writer.close()
        if self.error is not None:
            raise BagError(f"bag writer failed: {self.error}") from self.error


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False, width=1000)


def _library_name() -> str:
    try:
        version = importlib.metadata.version("mcap")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return f"par4_ros cycle_recorder (mcap {version})"
