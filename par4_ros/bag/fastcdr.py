"""Fast decoding of the few message types a cycle analysis reads in bulk, straight from CDR bytes.

A generic deserialiser builds one Python object per field and per trajectory point; for a shift's
bag (10^5 joint states, 10^3 trajectories of 500 points) that costs minutes. These decoders read
only the fields the analysis uses, with `struct`, from the little-endian CDR that rosbag2 stores
(XCDR1 plain encapsulation: a 4-byte header, then fields aligned to their size relative to the
first byte after it; a sequence is a uint32 count then its elements, aligned only if there are any).

The batch decoders (`joint_states`, `time_references`, `drive_states`) read many messages of one
type at once from a bag's chunk (par4_ros.bag.MessageBatch): the messages of one layout (the same
size and the same bytes before the numbers: frame id, joint names, drive and state) are one
(n, size) byte matrix whose columns are the fields, so a chunk costs a few numpy calls per layout
instead of a few Python calls per message.

Each decoder returns plain tuples and floats, or raises `FastPathError` when the bytes do not fit
the layout (an older definition of the type, big-endian data, a short buffer): the caller then uses
the generic deserialiser. Fields appended to a type's end by a newer definition are ignored. Layouts are those of ROS 2 Jazzy's sensor_msgs/JointState,
sensor_msgs/TimeReference, trajectory_msgs/JointTrajectory and par4_msgs/DriveState.
"""
from __future__ import annotations

import struct
from typing import Sequence

import numpy as np

_U32 = struct.Struct("<I")
_I32U32 = struct.Struct("<iI")
_F64 = struct.Struct("<d")
_LITTLE_ENDIAN_HEADERS = (b"\x00\x01", b"\x00\x03")   # CDR_LE, PL_CDR_LE


class FastPathError(ValueError):
    """The bytes do not have the layout this decoder reads."""


class _Cursor:
    __slots__ = ("data", "pos", "end")

    def __init__(self, raw) -> None:
        data = memoryview(raw)
        if len(data) < 4 or bytes(data[:2]) not in _LITTLE_ENDIAN_HEADERS:
            raise FastPathError("not little-endian CDR")
        self.data = data[4:]
        self.pos = 0
        self.end = len(self.data)

    def _align(self, size: int) -> None:
        self.pos += -self.pos % size

    def _check(self, size: int) -> None:
        if self.pos + size > self.end:
            raise FastPathError("buffer too short")

    def u32(self) -> int:
        self._align(4)
        self._check(4)
        value = _U32.unpack_from(self.data, self.pos)[0]
        self.pos += 4
        return value

    def u8(self) -> int:
        self._check(1)
        value = self.data[self.pos]
        self.pos += 1
        return value

    def u16(self) -> int:
        self._align(2)
        self._check(2)
        value = self.data[self.pos] | (self.data[self.pos + 1] << 8)
        self.pos += 2
        return value

    def time(self) -> tuple[int, int]:
        """builtin_interfaces Time or Duration: int32 sec, uint32 nanosec."""
        self._align(4)
        self._check(8)
        value = _I32U32.unpack_from(self.data, self.pos)
        self.pos += 8
        return value

    def f64(self) -> float:
        self._align(8)
        self._check(8)
        value = _F64.unpack_from(self.data, self.pos)[0]
        self.pos += 8
        return value

    def string(self) -> str:
        length = self.u32()
        if length == 0:
            return ""
        self._check(length)
        text = bytes(self.data[self.pos:self.pos + length - 1]).decode("utf-8", "replace")  # without the NUL
        self.pos += length
        return text

    def strings(self) -> list[str]:
        return [self.string() for _ in range(self.u32())]

    def f64_seq(self) -> tuple[float, ...]:
        count = self.u32()
        if count == 0:
            return ()
        if count > 1 << 20:
            raise FastPathError("implausible sequence length")
        self._align(8)
        self._check(8 * count)
        value = struct.unpack_from(f"<{count}d", self.data, self.pos)
        self.pos += 8 * count
        return value

    def header(self) -> tuple[float, str]:
        sec, nanosec = self.time()
        return sec + nanosec * 1e-9, self.string()

    def finish(self) -> None:
        """Every field was there. Bytes left over are not an error: rclpy's serialize_message
        leaves its size estimate's slack at the end (several bytes after an empty float64[])."""
        if self.pos > self.end:
            raise FastPathError("buffer too short")


_JOINT_STATE_LAYOUTS: dict[int, tuple[bytes, list[str], struct.Struct, tuple[int, int, int], tuple[int, int, int]]] = {}


def _sequences_format(start: int, counts: Sequence[int]) -> tuple[struct.Struct, tuple[int, ...]]:
    """Struct reading float64 sequences of the given lengths from payload offset start (with the
    count fields and alignment pads); and the positions of the counts in its result."""
    fmt, pos, where, index = "<", start, [], 0
    for n in counts:
        pad = -pos % 4
        fmt += f"{pad}x" if pad else ""
        pos += pad
        fmt += "I"
        where.append(index)
        pos += 4
        index += 1
        if n:
            pad = -pos % 8
            fmt += f"{pad}x" if pad else ""
            pos += pad + 8 * n
            fmt += f"{n}d"
            index += n
    return struct.Struct(fmt), tuple(where)


def joint_state(raw) -> tuple[float, list[str], tuple, tuple, tuple]:
    """sensor_msgs/JointState -> (stamp s, names, position, velocity, effort).

    A stream repeats its frame id and joint names: after the first message of a layout (same size,
    same bytes up to the arrays), the arrays come out of one precompiled struct."""
    size = len(raw)
    layout = _JOINT_STATE_LAYOUTS.get(size)
    if layout is not None:
        prefix, names, tail, where, counts = layout
        if raw[12:12 + len(prefix)] == prefix and bytes(raw[:2]) in _LITTLE_ENDIAN_HEADERS:
            values = tail.unpack_from(raw, 12 + len(prefix))
            if (values[where[0]], values[where[1]], values[where[2]]) == counts:
                sec, nanosec = _I32U32.unpack_from(raw, 4)
                a, b, c = where
                return (sec + nanosec * 1e-9, names, values[a + 1:a + 1 + counts[0]],
                        values[b + 1:b + 1 + counts[1]], values[c + 1:c + 1 + counts[2]])
    result = _joint_state(raw)
    _remember_joint_state_layout(raw, result)
    return result


def _remember_joint_state_layout(raw, result) -> None:
    cursor = _Cursor(raw)
    cursor.header()
    cursor.strings()
    names_end = cursor.pos            # payload offset where the arrays begin
    counts = tuple(len(v) for v in result[2:5])
    tail, where = _sequences_format(names_end, counts)
    if 4 + names_end + tail.size <= len(raw):
        if len(_JOINT_STATE_LAYOUTS) > 64:
            _JOINT_STATE_LAYOUTS.clear()
        _JOINT_STATE_LAYOUTS[len(raw)] = (bytes(raw[12:4 + names_end]), result[1], tail, where, counts)


def _joint_state(raw) -> tuple[float, list[str], tuple, tuple, tuple]:
    cursor = _Cursor(raw)
    stamp, _ = cursor.header()
    names = cursor.strings()
    position, velocity, effort = cursor.f64_seq(), cursor.f64_seq(), cursor.f64_seq()
    cursor.finish()
    return stamp, names, position, velocity, effort


def time_reference(raw) -> tuple[float, float]:
    """sensor_msgs/TimeReference -> (header stamp s, time_ref s)."""
    if len(raw) < 16 or bytes(raw[:2]) not in _LITTLE_ENDIAN_HEADERS:
        raise FastPathError("not little-endian CDR")
    sec, nanosec = _I32U32.unpack_from(raw, 4)
    frame = _U32.unpack_from(raw, 12)[0]
    offset = 8 + 4 + frame
    offset += -offset % 4                    # time_ref, 4-aligned in the payload
    if 4 + offset + 12 > len(raw):           # time_ref and the source's length at least
        raise FastPathError("buffer too short")
    ref_sec, ref_nanosec = _I32U32.unpack_from(raw, 4 + offset)
    return sec + nanosec * 1e-9, ref_sec + ref_nanosec * 1e-9


def joint_trajectory(raw) -> tuple[float, list[str], list[tuple], list[tuple], list[tuple], list[float]]:
    """trajectory_msgs/JointTrajectory -> (stamp s, joint names, positions, velocities,
    accelerations (per point each: an (N, n) array when every point has the same layout, else one
    tuple per point), time_from_start s per point)."""
    cursor = _Cursor(raw)
    stamp, _ = cursor.header()
    names = cursor.strings()
    count = cursor.u32()
    if count > 1 << 22:
        raise FastPathError("implausible point count")
    starts = []
    positions, velocities, accelerations, times = [], [], [], []
    seq = cursor.f64_seq
    when = cursor.time
    for index in range(count):
        starts.append(cursor.pos)
        positions.append(seq())
        velocities.append(seq())
        accelerations.append(seq())
        seq()                       # effort
        sec, nanosec = when()
        times.append(sec + nanosec * 1e-9)
        if index == 3 and count > 8:
            fast = _regular_points(raw, cursor, starts, positions, velocities, accelerations, count)
            if fast is not None:
                return (stamp, names, *fast)
    cursor.finish()
    return stamp, names, positions, velocities, accelerations, times


def _regular_points(raw, cursor, starts, positions, velocities, accelerations, count):
    """The points of a trajectory whose points all share the first ones' layout, read as strided
    numpy arrays (a 1500-point message in a millisecond); None if they do not (counts differ).

    From point 1 on the alignment repeats every two points (every point when its size is a
    multiple of 8); point 0 may differ (its start is aligned differently) and comes parsed."""
    import numpy as np

    period = starts[3] - starts[1]
    if period % 8:
        return None
    sizes = (len(positions[0]), len(velocities[0]), len(accelerations[0]))
    if any((len(positions[k]), len(velocities[k]), len(accelerations[k])) != sizes for k in range(4)):
        return None
    data = np.frombuffer(raw, dtype=np.uint8)[4:]
    out = [np.empty((count, n)) for n in sizes]
    seconds = np.empty(count)
    for field, rows in enumerate((positions, velocities, accelerations)):
        out[field][0] = rows[0]
    first = _Cursor(raw)
    first.pos = starts[0]
    for size in (*sizes, 0):
        first.f64_seq()
    sec, nanosec = first.time()
    seconds[0] = sec + nanosec * 1e-9
    end = starts[1]
    for parity in (0, 1):                      # points 1, 3, 5, ... and 2, 4, 6, ...
        indices = np.arange(1 + parity, count, 2)
        if indices.size == 0:
            continue
        origin = starts[1 + parity]
        bases = origin + period * np.arange(indices.size)
        probe = _Cursor(raw)
        probe.pos = origin
        layout = []
        for size in (*sizes, 0):
            count_at = probe.pos + (-probe.pos % 4)
            probe.u32()
            values_at = None
            if size:
                probe._align(8)
                values_at = probe.pos
                probe.pos += 8 * size
            layout.append((count_at - origin, None if values_at is None else values_at - origin))
        probe._align(4)
        time_at = probe.pos - origin
        point_end = probe.pos + 8 - origin
        if 4 + int(bases[-1]) + point_end > len(raw):
            return None
        for field, (count_at, values_at) in enumerate(layout):
            counts = data[(bases + count_at)[:, None] + np.arange(4)].copy().view("<u4")[:, 0]
            expected = sizes[field] if field < 3 else 0
            if np.any(counts != expected):
                return None
            if field < 3 and expected:
                out[field][indices] = data[(bases + values_at)[:, None] + np.arange(8 * expected)].copy().view("<f8")
        stamp = data[(bases + time_at)[:, None] + np.arange(8)].copy()
        seconds[indices] = stamp[:, :4].copy().view("<i4")[:, 0] + stamp[:, 4:].copy().view("<u4")[:, 0] * 1e-9
        end = max(end, int(bases[-1]) + point_end)
    cursor.pos = end
    cursor.finish()
    return out[0], out[1], out[2], seconds.tolist()


def joint_trajectory_stamp(raw) -> float:
    """The header stamp of a trajectory_msgs/JointTrajectory (s)."""
    if len(raw) < 12 or bytes(raw[:2]) not in _LITTLE_ENDIAN_HEADERS:
        raise FastPathError("not little-endian CDR")
    sec, nanosec = _I32U32.unpack_from(raw, 4)
    return sec + nanosec * 1e-9


def joint_trajectory_header(raw) -> tuple[int, int, str, int]:
    """(stamp sec, stamp nanosec, frame_id, number of points) of a trajectory_msgs/JointTrajectory,
    without reading the points."""
    cursor = _Cursor(raw)
    sec, nanosec = cursor.time()
    frame_id = cursor.string()
    cursor.strings()  # joint_names
    points = cursor.u32()
    cursor.finish()
    return sec, nanosec, frame_id, points


_DRIVE_STATE_LAYOUTS: dict[int, list[tuple[bytes, dict, int]]] = {}   # size -> (prefix, fields, offset)
_FIVE_F64 = struct.Struct("<5d")


def drive_state(raw) -> dict:
    """par4_msgs/DriveState (with playback_delay) -> the fields a cycle analysis reads.

    Everything but the stamp and the five float64 at the end (position ... playback_delay) repeats
    from message to message of a drive in one state: parsed once per such layout."""
    size = len(raw)
    for prefix, fields, offset in _DRIVE_STATE_LAYOUTS.get(size, ()):
        if raw[12:offset] == prefix:
            sec, nanosec = _I32U32.unpack_from(raw, 4)
            values = _FIVE_F64.unpack_from(raw, offset)
            out = dict(fields)
            out["stamp"] = sec + nanosec * 1e-9
            out["following_error"], out["playback_delay"] = values[3], values[4]
            return out
    cursor = _Cursor(raw)
    stamp, _ = cursor.header()
    joint_name = cursor.string()
    cursor.u8()                     # node_id
    state = cursor.u8()
    state_name = cursor.string()
    cursor.u16()                    # statusword
    cursor.u8()                     # mode_of_operation
    cursor.string()                 # nmt_state
    cursor.u8()                     # heartbeat_ok
    emcy_code = cursor.u16()
    emcy_text = cursor.string()
    cursor._align(8)
    doubles_at = 4 + cursor.pos
    for _ in range(3):              # position, velocity, torque
        cursor.f64()
    following_error = cursor.f64()
    playback_delay = cursor.f64()
    cursor.finish()
    fields = {"stamp": stamp, "joint_name": joint_name, "state": state, "state_name": state_name,
              "last_emcy_code": emcy_code, "last_emcy_text": emcy_text, "following_error": following_error,
              "playback_delay": playback_delay}
    layouts = _DRIVE_STATE_LAYOUTS.setdefault(size, [])
    if len(layouts) >= 16:
        layouts.pop(0)
    layouts.append((bytes(raw[12:doubles_at]), fields, doubles_at))
    return dict(fields)


# ---------------------------------------------------------------------------------------------
# Batch decoders: many messages of one type at once (data: uint8 buffer, offsets/sizes: int64)
def _matrix(data: np.ndarray, offsets: np.ndarray, size: int) -> np.ndarray:
    """The messages starting at offsets (all of `size` bytes) as rows of a (n, size) byte matrix."""
    return data[offsets[:, None] + np.arange(size)]


def _column(rows: np.ndarray, at: int, dtype: str) -> np.ndarray:
    width = np.dtype(dtype).itemsize
    return np.ascontiguousarray(rows[:, at:at + width]).view(dtype)[:, 0]


def _doubles(rows: np.ndarray, at: int, count: int) -> np.ndarray:
    return np.ascontiguousarray(rows[:, at:at + 8 * count]).view("<f8")


def _stamps(rows: np.ndarray) -> np.ndarray:
    """Header stamps (s) of the rows, as the scalar decoders compute them (sec + nanosec * 1e-9)."""
    return _column(rows, 4, "<i4").astype(float) + _column(rows, 8, "<u4").astype(float) * 1e-9


def _little_endian(rows: np.ndarray) -> np.ndarray:
    return (rows[:, 0] == 0) & ((rows[:, 1] == 1) | (rows[:, 1] == 3))


def _layouts(data, offsets, sizes, learn):
    """Group messages by layout: for each size, the first message not yet placed is decoded by
    learn(raw) -> (prefix end, layout) (FastPathError: it goes to the generic decoder), and every
    message of that size whose bytes 12..prefix end equal its own shares its layout. Yields
    (indices, rows, layout); returns nothing for the failed ones, which `failed` collects."""
    failed: list[int] = []
    groups = []
    for size in np.unique(sizes).tolist():
        members = np.flatnonzero(sizes == size)
        rows = _matrix(data, offsets[members], size)
        good = _little_endian(rows)
        failed.extend(members[~good].tolist())
        members, rows = members[good], rows[good]
        while members.size:
            first = int(offsets[members[0]])
            raw = memoryview(data)[first:first + size]
            try:
                end, layout = learn(raw)
            except FastPathError:
                failed.append(int(members[0]))
                members, rows = members[1:], rows[1:]
                continue
            same = (rows[:, 12:end] == rows[0, 12:end]).all(axis=1)
            groups.append((members[same], rows[same], layout))
            members, rows = members[~same], rows[~same]
    return groups, failed


def _sequence_offsets(start: int, counts: Sequence[int]) -> list[tuple[int, int]]:
    """(count offset, data offset) in the payload of float64 sequences of the given lengths from start."""
    out, pos = [], start
    for n in counts:
        pos += -pos % 4
        count_at = pos
        pos += 4
        if n:
            pos += -pos % 8
        out.append((count_at, pos))
        pos += 8 * n
    return out


def joint_states(data: np.ndarray, offsets: np.ndarray, sizes: np.ndarray):
    """Many sensor_msgs/JointState -> ([(indices, names, stamps, position (n, k), effort (n, m))],
    failed indices). One entry per layout; failed ones need the generic decoder."""

    def learn(raw):
        stamp, names, position, velocity, effort = _joint_state(raw)
        cursor = _Cursor(raw)
        cursor.header()
        cursor.strings()
        counts = (len(position), len(velocity), len(effort))
        places = _sequence_offsets(cursor.pos, counts)
        if 4 + places[-1][1] + 8 * counts[-1] > len(raw):
            raise FastPathError("buffer too short")
        return 4 + cursor.pos, (names, counts, places)

    groups, failed = _layouts(data, offsets, sizes, learn)
    out = []
    for members, rows, (names, counts, places) in groups:
        same = np.ones(members.size, dtype=bool)
        for n, (count_at, _) in zip(counts, places):
            same &= _column(rows, 4 + count_at, "<u4") == n
        failed.extend(members[~same].tolist())
        members, rows = members[same], rows[same]
        if not members.size:
            continue
        position = _doubles(rows, 4 + places[0][1], counts[0])
        effort = _doubles(rows, 4 + places[2][1], counts[2])
        out.append((members, names, _stamps(rows), position, effort))
    return out, sorted(failed)


def time_references(data: np.ndarray, offsets: np.ndarray, sizes: np.ndarray):
    """Many sensor_msgs/TimeReference -> (indices, stamps, time_ref s, failed indices)."""
    decoded, failed = [], []
    stamps, references = [], []
    for size in np.unique(sizes).tolist():
        members = np.flatnonzero(sizes == size)
        if size < 16:
            failed.extend(members.tolist())
            continue
        rows = _matrix(data, offsets[members], size)
        frame = _column(rows, 12, "<u4").astype(np.int64)
        at = 8 + 4 + frame
        at += -at % 4
        good = _little_endian(rows) & (4 + at + 12 <= size)
        failed.extend(members[~good].tolist())
        members, rows, at = members[good], rows[good], at[good]
        if not members.size:
            continue
        picked = rows[np.arange(members.size)[:, None], (4 + at)[:, None] + np.arange(8)]
        decoded.append(members)
        stamps.append(_stamps(rows))
        references.append(_column(picked, 0, "<i4").astype(float) + _column(picked, 4, "<u4").astype(float) * 1e-9)
    if not decoded:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), sorted(failed)
    members = np.concatenate(decoded)
    order = np.argsort(members, kind="stable")
    return members[order], np.concatenate(stamps)[order], np.concatenate(references)[order], sorted(failed)


def drive_states(data: np.ndarray, offsets: np.ndarray, sizes: np.ndarray):
    """Many par4_msgs/DriveState (with playback_delay) -> ([(indices, fields, stamps, following error,
    playback delay)], failed indices); fields: what repeats within a layout (joint_name, state,
    state_name, last_emcy_code, last_emcy_text)."""

    def learn(raw):
        fields = drive_state(raw)
        for prefix, layout_fields, doubles_at in _DRIVE_STATE_LAYOUTS.get(len(raw), ()):
            if raw[12:doubles_at] == prefix:
                break
        else:
            raise FastPathError("no layout")
        del fields["stamp"], fields["following_error"], fields["playback_delay"]
        return doubles_at, (fields, doubles_at)

    groups, failed = _layouts(data, offsets, sizes, learn)
    out = []
    for members, rows, (fields, doubles_at) in groups:
        values = _doubles(rows, doubles_at, 5)
        out.append((members, fields, _stamps(rows), values[:, 3].copy(), values[:, 4].copy()))
    return out, sorted(failed)


__all__ = ["FastPathError", "drive_state", "drive_states", "joint_state", "joint_states", "joint_trajectory",
           "joint_trajectory_stamp", "time_reference", "time_references"]
