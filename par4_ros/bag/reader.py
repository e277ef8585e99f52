"""Read rosbag2 bags (MCAP or sqlite3 storage, as ros2 bag record or cycle_recorder write them).

Decoding uses the definitions embedded in the bag, so no ROS install is needed; types a bag does not
describe (sqlite3 bags of older rosbag2 versions) fall back to the Jazzy standard types plus par4_msgs
read from the installed .msg files. Every failure becomes a BagError whose message names the bag and
what is wrong with it (missing, no metadata.yaml, truncated, corrupt, unknown type).
"""
from __future__ import annotations

import pathlib
import struct
from dataclasses import dataclass
from typing import Any, Iterable, Iterator

from .errors import BagError
from .msgdefs import SEPARATOR, interface_file, normalize_type_name


@dataclass(frozen=True)
class TopicSummary:
    name: str
    type_name: str
    message_count: int


@dataclass(frozen=True)
class BagMessage:
    topic: str
    log_time_ns: int     # receive time recorded in the bag
    message: Any         # decoded message (attributes as in the .msg: header.stamp.sec, position, ...)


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


def _bag_directory(path: pathlib.Path) -> pathlib.Path:
    if not path.exists():
        raise BagError(f"{path}: no such bag (expected a rosbag2 directory with metadata.yaml)")
    if path.is_file():
        if (path.parent / "metadata.yaml").is_file():
            return path.parent
        raise BagError(f"{path}: a storage file without the bag's metadata.yaml next to it; "
                       "pass the bag directory (or rebuild the metadata with `ros2 bag reindex`)")
    if not (path / "metadata.yaml").is_file():
        raise BagError(f"{path}: not a rosbag2 bag (no metadata.yaml; an interrupted recording may need "
                       "`ros2 bag reindex`)")
    return path


class BagReader:
    """Open a bag for reading: `with BagReader(path) as bag: bag.topics(); bag.messages([...])`."""

    def __init__(self, path: str | pathlib.Path) -> None:
        self.path = _bag_directory(pathlib.Path(path))
        self._reader = None

    def __enter__(self) -> "BagReader":
        from rosbags.highlevel import AnyReader

        try:
            self._reader = AnyReader([self.path], default_typestore=_fallback_typestore())
            self._reader.open()
        except BagError:
            raise
        except Exception as error:  # rosbags raises several kinds for unreadable bags
            self._reader = None
            raise BagError(f"{self.path}: cannot open bag: {_describe(error)}") from error
        return self

    def __exit__(self, *exc_info) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # noqa: BLE001 (closing a broken bag must not hide the first error)
                pass
            self._reader = None

    def topics(self) -> list[TopicSummary]:
        reader = self._require()
        counts: dict[tuple[str, str], int] = {}
        for connection in reader.connections:
            key = (connection.topic, connection.msgtype)
            counts[key] = counts.get(key, 0) + connection.msgcount
        return [TopicSummary(topic, msgtype, count) for (topic, msgtype), count in counts.items()]

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Decoded messages of the given topics (all if None), in receive-time order."""
        reader = self._require()
        wanted = None if topics is None else set(topics)
        connections = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        try:
            for connection, timestamp, raw in reader.messages(connections=connections):
                try:
                    message = reader.deserialize(raw, connection.msgtype)
                except Exception as error:
                    raise BagError(f"{self.path}: a {connection.msgtype} message on {connection.topic} "
                                   f"cannot be decoded ({_describe(error)}); the bag is corrupt") from error
                yield BagMessage(connection.topic, int(timestamp), message)
        except BagError:
            raise
        except Exception as error:
            raise BagError(f"{self.path}: cannot read messages: {_describe(error)} "
                           "(truncated or corrupt bag)") from error

    def read(self, topics: Iterable[str] | None = None) -> dict[str, list[BagMessage]]:
        """All decoded messages of the given topics, grouped by topic."""
        grouped: dict[str, list[BagMessage]] = {}
        for item in self.messages(topics):
            grouped.setdefault(item.topic, []).append(item)
        return grouped

    def _require(self):
        if self._reader is None:
            raise BagError(f"{self.path}: bag is not open")
        return self._reader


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
