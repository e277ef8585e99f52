"""Read rosbag2 bags (MCAP or sqlite3 storage, as ros2 bag record or cycle_recorder write them).

MCAP storage is read as a stream, one record after the other, with the `mcap` library's record
reader: memory stays bounded by a chunk, whatever the bag's length, and a file that is still being
written, or whose writer was killed (no summary, no footer, a last chunk cut short), is read up to its
last complete chunk; `truncated` then says where it ended. Such a bag may lack metadata.yaml too: the
.mcap file (or the directory holding it) is enough. A split bag (`<bag>_0.mcap`, `<bag>_1.mcap`, ...:
par4_ros.bag.split) is read as one recording, file after file in recording order, its last file
possibly unfinished; `files()` gives each file's time range. Messages come in log-time order (a reorder window
of REORDER_WINDOW_S puts right what a writer wrote slightly out of order; cycle_recorder writes them
in order), one at a time (`messages`) or a chunk's worth at a time (`batches`: arrays of log times,
channels and byte offsets into one buffer, for readers that decode many messages of a type with
numpy). sqlite3 bags go through rosbags' reader.

Decoding uses the definitions embedded in the bag, so no ROS install is needed; types a bag does not
describe (sqlite3 bags of older rosbag2 versions) fall back to the Jazzy standard types plus par4_msgs
read from the installed .msg files. Each message is decoded only when asked (`BagMessage.message`),
so a reader of a few fields can take the raw CDR bytes (`BagMessage.raw`) and skip the rest. Every
failure becomes a BagError whose message names the bag and what is wrong with it.
"""
from __future__ import annotations

import pathlib
import struct
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

import numpy as np
import yaml

from .errors import BagError
from .msgdefs import SEPARATOR, interface_file, normalize_type_name
from .split import in_recording_order, storage_index

REORDER_WINDOW_S = 2.0


@dataclass(frozen=True)
class FileSummary:
    """One storage file of a bag: its messages' log-time range and count."""
    path: pathlib.Path
    start_ns: int
    end_ns: int
    message_count: int
    finished: bool         # summary and footer written (False: the writer is running or was killed)


@dataclass(frozen=True)
class TopicSummary:
    name: str
    type_name: str
    message_count: int     # -1: unknown (an unfinished bag without metadata)


class BagMessage:
    """One recorded message: topic, receive time, raw CDR bytes; `message` decodes it (once)."""

    __slots__ = ("topic", "log_time_ns", "type_name", "raw", "definition", "_decode", "_message")

    def __init__(self, topic: str, log_time_ns: int, type_name: str, raw, decode, message=None,
                 definition: str = "") -> None:
        self.topic = topic
        self.log_time_ns = log_time_ns
        self.type_name = type_name
        self.raw = raw
        self.definition = definition   # the schema text the bag holds for the type ('' if none)
        self._decode = decode
        self._message = message

    @property
    def message(self) -> Any:
        if self._message is None:
            self._message = self._decode(self)
        return self._message


class MessageBatch:
    """Messages of one stretch of a bag in log-time order, as arrays over one byte buffer.

    Message i is on channel `channel[i]` (`channels[channel[i]]` = (topic, type, definition)), was
    received at `log_time_ns[i]` and its CDR bytes are data[offset[i]:offset[i] + size[i]]."""

    __slots__ = ("data", "channel", "log_time_ns", "offset", "size", "channels", "_decode")

    def __init__(self, data: np.ndarray, channel: np.ndarray, log_time_ns: np.ndarray, offset: np.ndarray,
                 size: np.ndarray, channels: list[tuple[str, str, str]], decode) -> None:
        self.data, self.channel, self.log_time_ns, self.offset, self.size = data, channel, log_time_ns, offset, size
        self.channels = channels
        self._decode = decode

    def __len__(self) -> int:
        return int(self.channel.size)

    def indices(self, topic: str) -> np.ndarray:
        """Positions (in log-time order) of the messages of one topic."""
        ids = [i for i, entry in enumerate(self.channels) if entry[0] == topic]
        if not ids:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(np.isin(self.channel, ids))

    def split(self, seconds: float) -> list["MessageBatch"]:
        """The batch cut into consecutive batches of at most `seconds` of log time each."""
        log = self.log_time_ns
        if not log.size or int(log[-1] - log[0]) <= seconds * 1e9:
            return [self]
        edges = np.arange(int(log[0]), int(log[-1]) + 1, int(seconds * 1e9))[1:]
        cuts = [0, *np.unique(np.searchsorted(log, edges, side="left")).tolist(), log.size]
        return [self._part(lo, hi) for lo, hi in zip(cuts[:-1], cuts[1:]) if hi > lo]

    def _part(self, lo: int, hi: int) -> "MessageBatch":
        return MessageBatch(self.data, self.channel[lo:hi], self.log_time_ns[lo:hi], self.offset[lo:hi],
                            self.size[lo:hi], self.channels, self._decode)

    def raw(self, i: int) -> memoryview:
        start = int(self.offset[i])
        return memoryview(self.data)[start:start + int(self.size[i])]

    def message(self, i: int) -> BagMessage:
        topic, type_name, definition = self.channels[int(self.channel[i])]
        return BagMessage(topic, int(self.log_time_ns[i]), type_name, self.raw(i), self._decode,
                          definition=definition)


class _Pieces:
    """Message records collected from chunks, released in log-time order once the stream has gone
    REORDER_WINDOW_S past them (what a writer wrote slightly out of order is put right)."""

    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.count = 0
        self.newest = -1

    def add(self, data, channel, log, offset, size) -> None:
        if channel.size:
            self.parts.append((data, channel, log, offset, size))
            self.count += int(channel.size)
            self.newest = max(self.newest, int(log.max()))

    def release(self, threshold: int | None):
        """(data, channel, log, offset, size) of the records with log time <= threshold (all if None),
        sorted by log time (ties in file order); the rest is kept."""
        if not self.parts:
            return None
        if len(self.parts) == 1:
            data, channel, log, offset, size = self.parts[0]
        else:
            bases = np.cumsum([0] + [part[0].size for part in self.parts[:-1]])
            data = np.concatenate([part[0] for part in self.parts])
            channel = np.concatenate([part[1] for part in self.parts])
            log = np.concatenate([part[2] for part in self.parts])
            offset = np.concatenate([part[3] + base for part, base in zip(self.parts, bases)])
            size = np.concatenate([part[4] for part in self.parts])
        order = np.argsort(log, kind="stable")
        ready = order.size if threshold is None else int(np.searchsorted(log[order], threshold, side="right"))
        out, rest = order[:ready], order[ready:]
        self.parts, self.count = [], 0
        if rest.size:   # kept for the next release: only the bytes they need
            lo, hi = int(offset[rest].min()), int((offset[rest] + size[rest]).max())
            if hi - lo <= 2 * int(size[rest].sum()) + 65536:
                kept, kept_offset = data[lo:hi].copy(), offset[rest] - lo
            else:
                pieces = [data[o:o + n] for o, n in zip(offset[rest].tolist(), size[rest].tolist())]
                kept = np.concatenate(pieces)
                kept_offset = np.concatenate(([0], np.cumsum(size[rest])[:-1])).astype(np.int64)
            self.add(kept, channel[rest], log[rest], kept_offset, size[rest])
        if not out.size:
            return None
        return data, channel[out], log[out], offset[out], size[out]


def _fallback_typestore():
    """Jazzy's standard types plus par4_msgs from its installed .msg files."""
    from rosbags.typesys import Stores, get_typestore
    from rosbags.typesys.msg import get_types_from_msg

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for base in ("ErrorCode", "MotionLimits", "CycleSpec", "DriveState", "CycleMetrics", "CycleEvent"):
        path = interface_file(f"par4_msgs/msg/{base}", ".msg")
        if path is not None:
            types.update(get_types_from_msg(path.read_text(encoding="utf-8"), f"par4_msgs/msg/{base}"))
    if types:
        store.register(types)
    return store


def _metadata(directory: pathlib.Path) -> dict | None:
    path = directory / "metadata.yaml"
    if not path.is_file():
        return None
    try:
        loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
        document = yaml.load(path.read_text(encoding="utf-8"), Loader=loader)  # noqa: S506 (a safe loader)
        return document["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError) as error:
        raise BagError(f"{directory}: metadata.yaml is unreadable ({error})") from error


def _locate(path: pathlib.Path) -> tuple[pathlib.Path, dict | None, list[pathlib.Path], str]:
    """(bag directory, metadata or None, storage files, storage id) of a bag directory or .mcap file."""
    if not path.exists():
        raise BagError(f"{path}: no such bag (expected a rosbag2 directory with metadata.yaml)")
    if path.is_file():
        if path.suffix != ".mcap":
            if (path.parent / "metadata.yaml").is_file():
                path = path.parent
            else:
                raise BagError(f"{path}: a storage file without the bag's metadata.yaml next to it; "
                               "pass the bag directory")
        else:
            return path.parent, None, [path], "mcap"
    metadata = _metadata(path)
    if metadata is None:
        files = in_recording_order(path.glob("*.mcap"))
        if not files:
            raise BagError(f"{path}: not a rosbag2 bag (no metadata.yaml and no .mcap file)")
        return path, None, files, "mcap"
    storage = str(metadata.get("storage_identifier", ""))
    names = metadata.get("relative_file_paths") or []
    files = [path / name for name in names if (path / name).exists()]
    if storage == "mcap" and files:
        files += _unlisted_continuations(path, files)
    if storage == "mcap" and not files:
        files = in_recording_order(path.glob("*.mcap"))
    if storage == "mcap" and not files:
        raise BagError(f"{path}: metadata.yaml names {names} but no such .mcap file is there")
    return path, metadata, files, storage


def _unlisted_continuations(directory: pathlib.Path, listed: list[pathlib.Path]) -> list[pathlib.Path]:
    """Storage files of a split bag numbered after the last one metadata.yaml lists: a writer killed
    between starting a file and rewriting metadata.yaml leaves one."""
    last = storage_index(listed[-1].name)
    if last is None:
        return []
    later = []
    for file in directory.glob("*.mcap"):
        named = storage_index(file.name)
        if named is not None and named[0] == last[0] and named[1] > last[1]:
            later.append(file)
    return in_recording_order(later)


class BagReader:
    """Open a bag for reading: `with BagReader(path) as bag: bag.topics(); bag.messages([...])`."""

    def __init__(self, path: str | pathlib.Path) -> None:
        self.path, self._metadata, self._files, self.storage = _locate(pathlib.Path(path))
        self._reader = None          # rosbags reader (sqlite3)
        self._typestore = None
        self._schemas: dict[int, tuple[str, str]] = {}      # MCAP schema id -> (type, definition)
        self._channels: dict[int, int] = {}    # MCAP channel id of the file being read -> index in _channel_list
        self._channel_list: list[tuple[str, str, str]] = []   # (topic, type, definition) of every channel read
        self._channel_index: dict[tuple[str, str, str], int] = {}   # the same channel in every file: one entry
        self._topics: list[TopicSummary] | None = None
        self.truncated: str | None = None   # where an unfinished MCAP file ended, once read
        self._open = False

    def __enter__(self) -> "BagReader":
        if self.storage != "mcap":
            from rosbags.highlevel import AnyReader

            try:
                self._reader = AnyReader([self.path], default_typestore=_fallback_typestore())
                self._reader.open()
            except Exception as error:  # rosbags raises several kinds for unreadable bags
                self._reader = None
                raise BagError(f"{self.path}: cannot open bag: {_describe(error)}") from error
        else:
            for file in self._files:
                _check_magic(file)
        self._open = True
        return self

    def __exit__(self, *exc_info) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # noqa: BLE001 (closing a broken bag must not hide the first error)
                pass
            self._reader = None
        self._open = False

    @property
    def storage_files(self) -> list[pathlib.Path]:
        """The bag's storage files in the order they are read (a split bag's in recording order)."""
        return list(self._files)

    # -- topics ----------------------------------------------------------------------------------
    def topics(self) -> list[TopicSummary]:
        self._require()
        if self._topics is not None:
            return self._topics
        if self._reader is not None:
            counts: dict[tuple[str, str], int] = {}
            for connection in self._reader.connections:
                key = (connection.topic, connection.msgtype)
                counts[key] = counts.get(key, 0) + connection.msgcount
            self._topics = [TopicSummary(topic, msgtype, count) for (topic, msgtype), count in counts.items()]
            return self._topics
        summaries = self._summary_topics()
        if summaries is None and self._metadata is not None:
            summaries = [TopicSummary(entry["topic_metadata"]["name"], entry["topic_metadata"]["type"],
                                      int(entry.get("message_count", -1)))
                         for entry in self._metadata.get("topics_with_message_count") or []]
        if not summaries:
            summaries = self._scan_topics()   # an unfinished file without metadata: read its channels
        self._topics = summaries
        return summaries

    def _summary_topics(self) -> list[TopicSummary] | None:
        """Channels and counts from the summary section of finished MCAP files (None if any lacks one)."""
        from mcap.reader import SeekingReader

        counts: dict[tuple[str, str], int] = {}
        for file in self._files:
            try:
                with open(file, "rb") as stream:
                    summary = SeekingReader(stream).get_summary()
            except Exception:  # noqa: BLE001 (no or broken summary: an unfinished file)
                return None
            if summary is None or not summary.channels:
                return None
            stats = summary.statistics.channel_message_counts if summary.statistics else {}
            for channel in summary.channels.values():
                schema = summary.schemas.get(channel.schema_id)
                type_name = schema.name if schema is not None else ""
                key = (channel.topic, type_name)
                counts[key] = counts.get(key, 0) + int(stats.get(channel.id, 0))
        return [TopicSummary(topic, type_name, count) for (topic, type_name), count in counts.items()]

    def files(self) -> list[FileSummary]:
        """The bag's MCAP storage files in recording order, each with its messages' log-time range and
        count: from its summary if it has one, else (an unfinished file) from what its complete chunks hold."""
        from mcap.reader import SeekingReader

        self._require()
        out = []
        for file in self._files if self.storage == "mcap" else []:
            try:
                with open(file, "rb") as stream:
                    statistics = SeekingReader(stream).get_summary().statistics
            except Exception:  # noqa: BLE001 (no or broken summary: an unfinished file)
                statistics = None
            if statistics is not None:
                out.append(FileSummary(file, int(statistics.message_start_time), int(statistics.message_end_time),
                                       int(statistics.message_count), True))
                continue
            saved = self._schemas, self._channels   # a batches() in progress keeps its file's ids
            self._schemas, self._channels = {}, {}
            count, start, end = 0, 0, 0
            try:
                for _, _, log, _, _ in self._records(file):
                    start = int(log.min()) if not count else min(start, int(log.min()))
                    end = max(end, int(log.max()))
                    count += int(log.size)
            finally:
                self._schemas, self._channels = saved
            out.append(FileSummary(file, start, end, count, False))
        return out

    def _scan_topics(self) -> list[TopicSummary]:
        found: dict[tuple[str, str], int] = {}
        for file in self._files:
            for record in self._records(file, scan=True):
                if record is not None:
                    found.setdefault(record, -1)
        return [TopicSummary(topic, type_name, count) for (topic, type_name), count in found.items()]

    # -- messages --------------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages of the given topics (all if None), in receive-time order, decoded on access."""
        for batch in self.batches(topics):
            for i in range(len(batch)):
                yield batch.message(i)

    def batches(self, topics: Iterable[str] | None = None) -> Iterator[MessageBatch]:
        """The messages of `messages`, in the same order, a chunk's worth at a time."""
        self._require()
        wanted = None if topics is None else set(topics)
        if self._reader is not None:
            yield from self._sqlite_batches(wanted)
            return
        window = int(REORDER_WINDOW_S * 1e9)
        pending = _Pieces()
        for file in self._files:
            self._schemas.clear()
            self._channels.clear()
            for piece in self._records(file, wanted=wanted):
                pending.add(*piece)
                batch = pending.release(pending.newest - window)
                if batch is not None:
                    yield MessageBatch(*batch, self._channel_list, self._decode)
        batch = pending.release(None)
        if batch is not None:
            yield MessageBatch(*batch, self._channel_list, self._decode)

    def read(self, topics: Iterable[str] | None = None) -> dict[str, list[BagMessage]]:
        """All messages of the given topics, grouped by topic (the whole bag in memory: small bags only)."""
        grouped: dict[str, list[BagMessage]] = {}
        for item in self.messages(topics):
            grouped.setdefault(item.topic, []).append(item)
        return grouped

    def _records(self, file: pathlib.Path, wanted: set[str] | None = None, scan: bool = False):
        """The message records of one MCAP file in file order, a chunk at a time as (data, channel,
        log time, offset, size) arrays (scan: (topic, type) of each channel instead).

        The records are walked here, one after the other: chunks are decompressed (CRC checked) and
        their records read; index and summary records are skipped unread, and a message of a topic
        not asked for costs a look at its channel id. The file ends cleanly at DataEnd or Footer;
        anything else (end of file, a record cut short) marks the bag unfinished."""
        try:
            stream = open(file, "rb")
        except OSError as error:
            raise BagError(f"{file}: cannot open: {error.strerror or error}") from error
        unpack = struct.unpack_from
        with stream:
            stream.read(8)   # magic, checked when the bag was opened
            while True:
                head = stream.read(9)
                if len(head) < 9:
                    self._stop(file, stream, EOFError("end of file"))
                    return
                opcode, length = head[0], unpack("<Q", head, 1)[0]
                if opcode in (0x02, 0x0F):      # Footer, DataEnd: the data section is complete
                    return
                if opcode not in (0x03, 0x04, 0x05, 0x06):   # indexes, statistics, metadata, ...
                    stream.seek(length, 1)
                    continue
                if length > 1 << 32:
                    self._stop(file, stream, ValueError(f"implausible record length {length}"))
                    return
                body = stream.read(length)
                if len(body) < length:
                    self._stop(file, stream, EOFError("a record cut short"))
                    return
                if opcode != 0x06:              # schema, channel or message outside chunks
                    yield from self._chunk_records(head + body, wanted, scan)
                    continue
                try:
                    data = _chunk_data(body)
                except Exception as error:  # noqa: BLE001 (a corrupt chunk: the end of what is usable)
                    self._stop(file, stream, error)
                    return
                yield from self._chunk_records(data, wanted, scan)

    def _stop(self, file, stream, error) -> None:
        self.truncated = (f"{file.name} ends after {stream.tell()} bytes without the MCAP footer "
                          f"({_describe(error)}): read up to its last complete chunk")

    def _chunk_records(self, data: bytes, wanted: set[str] | None, scan: bool):
        """The records of one decompressed chunk: schemas and channels are taken in, the messages (of
        the wanted topics) come out as one piece of arrays (see _records)."""
        from io import BytesIO

        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        channels = self._channels
        accepted: dict[int, int | None] = {}    # MCAP channel id -> index in _channel_list, None: not wanted
        unpack = struct.unpack_from
        picked_channel, picked_log, picked_offset, picked_size = [], [], [], []
        pos, end = 0, len(data)
        while pos + 9 <= end:
            opcode = data[pos]
            length = unpack("<Q", data, pos + 1)[0]
            body, pos = pos + 9, pos + 9 + length
            if pos > end:
                raise BagError(f"{self.path}: a chunk record runs past its chunk (corrupt bag)")
            if opcode == 0x05:    # Message: channel u16, sequence u32, log time u64, publish time u64, data
                if scan:
                    continue
                channel_id = unpack("<H", data, body)[0]
                index = accepted.get(channel_id, -1)
                if index == -1:
                    index = channels.get(channel_id)
                    if index is not None and wanted is not None and self._channel_list[index][0] not in wanted:
                        index = None
                    accepted[channel_id] = index
                if index is None:
                    continue
                picked_channel.append(index)
                picked_log.append(unpack("<Q", data, body + 6)[0])
                picked_offset.append(body + 22)
                picked_size.append(pos - body - 22)
            elif opcode == 0x03:  # Schema
                record = Schema.read(ReadDataStream(BytesIO(data[body:pos])))
                self._schemas[record.id] = (record.name, record.data.decode("utf-8", "replace"))
            elif opcode == 0x04:  # Channel
                record = Channel.read(ReadDataStream(BytesIO(data[body:pos])))
                type_name, definition = self._schemas.get(record.schema_id, ("", ""))
                entry = (record.topic, type_name, definition)
                index = self._channel_index.get(entry)
                if index is None:
                    index = self._channel_index[entry] = len(self._channel_list)
                    self._channel_list.append(entry)
                channels[record.id] = index
                accepted.pop(record.id, None)
                if scan:
                    yield (record.topic, type_name)
        if picked_channel:
            yield (np.frombuffer(data, dtype=np.uint8), np.asarray(picked_channel, dtype=np.int32),
                   np.asarray(picked_log, dtype=np.int64), np.asarray(picked_offset, dtype=np.int64),
                   np.asarray(picked_size, dtype=np.int64))

    def _decode(self, item: BagMessage):
        store = self._store_for(item.type_name, item.definition)
        raw = bytes(item.raw)
        try:
            return store.deserialize_cdr(raw, item.type_name)
        except Exception as error:
            if "size mismatch" in str(error):   # trailing slack (rclpy's serialize_message leaves some)
                try:
                    msgdef = store.get_msgdef(item.type_name)
                    decode = msgdef.deserialize_cdr_le if raw[1] else msgdef.deserialize_cdr_be
                    return decode(raw[4:], 0, msgdef.cls, store)[0]
                except Exception:  # noqa: BLE001 (reported below as the first error)
                    pass
            raise BagError(f"{self.path}: a {item.type_name} message on {item.topic} cannot be decoded "
                           f"({_describe(error)}); the bag is corrupt") from error

    def _store_for(self, type_name: str, definition: str):
        if self._typestore is None:
            self._typestore = {}
        store = self._typestore.get(definition)
        if store is None:   # the standard store only when a bag lacks definitions (it takes a while)
            store = _typestore_from_definition(type_name, definition) if definition else _fallback_typestore()
            self._typestore[definition] = store
        return store

    def _sqlite_batches(self, wanted, size: int = 2000):
        reader = self._reader
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return

        def decode(item):
            try:
                return reader.deserialize(bytes(item.raw), item.type_name)
            except Exception as error:
                raise BagError(f"{self.path}: a {item.type_name} message on {item.topic} cannot be decoded "
                               f"({_describe(error)}); the bag is corrupt") from error

        index_of: dict[int, int] = {}
        for connection in connections:
            index_of[connection.id] = len(self._channel_list)
            self._channel_list.append((connection.topic, connection.msgtype,
                                       getattr(connection, "msgdef", None) and connection.msgdef.data or ""))
        raws: list[bytes] = []
        channel: list[int] = []
        log: list[int] = []

        def batch() -> MessageBatch:
            sizes = np.asarray([len(raw) for raw in raws], dtype=np.int64)
            offsets = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
            data = np.frombuffer(b"".join(raws), dtype=np.uint8)
            out = MessageBatch(data, np.asarray(channel, dtype=np.int32), np.asarray(log, dtype=np.int64), offsets,
                               sizes, self._channel_list, decode)
            raws.clear(), channel.clear(), log.clear()
            return out

        try:
            for connection, timestamp, raw in reader.messages(connections=connections):
                raws.append(bytes(raw))
                channel.append(index_of[connection.id])
                log.append(int(timestamp))
                if len(raws) >= size:
                    yield batch()
        except BagError:
            raise
        except Exception as error:
            raise BagError(f"{self.path}: cannot read messages: {_describe(error)} "
                           "(truncated or corrupt bag)") from error
        if raws:
            yield batch()

    def _require(self):
        if not self._open:
            raise BagError(f"{self.path}: bag is not open")


def _chunk_data(body: bytes) -> bytes:
    """A Chunk record's records, decompressed and checked against its CRC. Body: message start and
    end time u64, uncompressed size u64, uncompressed CRC u32, compression (u32 length + text),
    records (u64 length + bytes)."""
    import zlib

    size, crc = struct.unpack_from("<QI", body, 16)
    name_length = struct.unpack_from("<I", body, 28)[0]
    compression = body[32:32 + name_length].decode("ascii", "replace")
    records_length = struct.unpack_from("<Q", body, 32 + name_length)[0]
    records = body[40 + name_length:40 + name_length + records_length]
    if len(records) != records_length:
        raise BagError("chunk shorter than it says")
    if compression == "zstd":
        import zstandard

        data = zstandard.decompress(records, size)
    elif compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(records)
    elif compression == "":
        data = records
    else:
        raise BagError(f"unsupported MCAP chunk compression {compression!r}")
    if crc and zlib.crc32(data) != crc:
        raise BagError("chunk CRC mismatch")
    return data


def _check_magic(file: pathlib.Path) -> None:
    try:
        with open(file, "rb") as stream:
            magic = stream.read(8)
    except OSError as error:
        raise BagError(f"{file}: cannot open: {error.strerror or error}") from error
    if magic != b"\x89MCAP0\r\n":
        raise BagError(f"{file}: not an MCAP file (bad magic {magic[:8]!r})")


def _typestore_from_definition(type_name: str, definition: str):
    """A rosbags typestore holding the type as the bag defines it (ros2msg schema text)."""
    from rosbags.typesys import Stores, get_typestore
    from rosbags.typesys.msg import get_types_from_msg

    store = get_typestore(Stores.EMPTY)
    types = {}
    try:
        for name, text in split_definition(definition, type_name).items():
            types.update(get_types_from_msg(text, name))
        store.register(types)
    except Exception:  # noqa: BLE001 (an odd schema: fall back to the standard definitions)
        return _fallback_typestore()
    return store


def _describe(error: BaseException) -> str:
    text = str(error).strip() or type(error).__name__
    if isinstance(error, struct.error):
        text = f"unexpected end of data ({text})"
    return text


def split_definition(definition: str, type_name: str) -> dict[str, str]:
    """ros2msg schema text -> {pkg/msg/Type: its own .msg text} (for checks and tools)."""
    blocks = definition.split("\n" + SEPARATOR + "\n")
    parts = {normalize_type_name(type_name): blocks[0]}
    for block in blocks[1:]:
        header, _, body = block.partition("\n")
        parts[normalize_type_name(header.removeprefix("MSG: ").strip())] = body
    return parts
