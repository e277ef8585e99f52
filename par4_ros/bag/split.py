"""Bag splitting (rosbag2's --max-bag-duration / --max-bag-size): the limits, the storage files' names.

A split bag is one directory holding `<bag>_0.mcap`, `<bag>_1.mcap`, ... in recording order, each a
self-contained MCAP file (its own schemas, channels, summary and chunk index), and one metadata.yaml
listing them (`relative_file_paths`, per-file `files`). A file ends at the first message that would
take it to `max_bagfile_duration` of log time (its messages span less than that) or that comes when
its bytes on the disk have reached `max_bagfile_size`; 0 turns a limit off, as in rosbag2.

Why a recorder left running wants this: an MCAP writer keeps one chunk index record per chunk for the
file's summary (about 1 kB each with the per-channel offsets), and a flushed chunk comes every
flush_interval; closing the file writes the index and lets it go. The duration limit bounds that
memory whatever the data rate; the size limit bounds a file's size on the disk.
"""
from __future__ import annotations

import re
from typing import BinaryIO

from .errors import BagError

# Below this a file would be mostly its own schemas (full definitions) and summary.
MIN_BAGFILE_SIZE = 64 * 1024
MAX_BAGFILE_SIZE = 1 << 50                   # 1 PiB: any disk
MAX_BAGFILE_DURATION_S = 365 * 24 * 3600     # a year


def check_split_limits(max_bagfile_duration_s: float, max_bagfile_size: int) -> None:
    """BagError with a one-line reason unless both limits are 0 (no split) or within their ranges."""
    for value, name in ((max_bagfile_duration_s, "max_bag_duration"), (max_bagfile_size, "max_bag_size")):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value:
            raise BagError(f"{name} must be a number, not {value!r}")
    if not 0 <= max_bagfile_duration_s <= MAX_BAGFILE_DURATION_S:
        raise BagError(f"max_bag_duration {max_bagfile_duration_s} s must be 0 (no split) or within "
                       f"(0, {MAX_BAGFILE_DURATION_S}] s")
    if max_bagfile_size != 0 and not MIN_BAGFILE_SIZE <= max_bagfile_size <= MAX_BAGFILE_SIZE:
        raise BagError(f"max_bag_size {max_bagfile_size} bytes must be 0 (no split) or within "
                       f"[{MIN_BAGFILE_SIZE}, {MAX_BAGFILE_SIZE}] bytes")


def storage_name(bag_name: str, index: int) -> str:
    """The index-th storage file of a bag, named as rosbag2 names them."""
    return f"{bag_name}_{index}.mcap"


def storage_index(file_name: str) -> tuple[str, int] | None:
    """(prefix, index) of `<prefix>_<index>.mcap`, None for a file not named so. The prefix is the bag's
    name when it was recorded (a bag directory renamed or copied keeps its files' names)."""
    match = re.fullmatch(r"(.*)_(\d+)\.mcap", file_name)
    return (match.group(1), int(match.group(2))) if match else None


def in_recording_order(files) -> list:
    """Storage files (paths) sorted by their index (bag_10 after bag_9), others after them by name."""
    def key(path):
        named = storage_index(path.name)
        return (0, named[0], named[1]) if named is not None else (1, path.name, 0)

    return sorted(files, key=key)


class CountingStream:
    """A binary file that counts the bytes written to it: a file's size on the disk so far, for the
    size limit, without a system call per message."""

    def __init__(self, stream: BinaryIO) -> None:
        self.stream = stream
        self.written = 0

    def write(self, data) -> int:
        self.written += len(data)
        return self.stream.write(data)

    def tell(self) -> int:
        return self.written

    def flush(self) -> None:
        self.stream.flush()

    def fileno(self) -> int:
        return self.stream.fileno()

    def close(self) -> None:
        self.stream.close()
