"""Message definitions and type hashes for bag connections, found like rosbag2 finds them (no ROS).

rosbag2 (Jazzy) stores each topic's schema as the type's .msg text followed by every type it depends
on, each after a line of 80 '=' and a 'MSG: pkg/Type' line, and tags each topic with the type's
RIHS01 hash. Both come from the interface packages on AMENT_PREFIX_PATH (share/<pkg>/msg/<Type>.msg
and the .json type description that rosidl generates next to it), so par4_msgs types get the same
treatment as the standard ones. When a type has no generated .json, the hash is computed from the
definitions with rosbags (which implements REP 2011's RIHS01).
"""
from __future__ import annotations

import json
import os
import pathlib
import re
from dataclasses import dataclass
from functools import lru_cache

from .errors import BagError

SEPARATOR = "=" * 80
PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
})
_TYPE_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*/msg/[A-Za-z][A-Za-z0-9_]*$")
_SOURCE_MSG_DIR = pathlib.Path(__file__).resolve().parents[2] / "par4_msgs_spec" / "msg"


@dataclass(frozen=True)
class TypeInfo:
    """What a bag needs to describe one message type."""

    name: str            # pkg/msg/Type
    definition: str      # ros2msg text, dependencies appended as rosbag2 does
    type_hash: str       # RIHS01_<hex>
    dependencies: tuple[str, ...]  # pkg/msg/Type of every nested type, in definition order


def normalize_type_name(name: str) -> str:
    """'pkg/Type' or 'pkg/msg/Type' -> 'pkg/msg/Type' (what the ROS graph and bags use)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    normalized = "/".join(parts)
    if not _TYPE_NAME.match(normalized):
        raise BagError(f"invalid message type name {name!r}: expected pkg/msg/Type")
    return normalized


def _share_dirs() -> list[pathlib.Path]:
    dirs = []
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(pathlib.Path(prefix, "share"))
    return dirs


@lru_cache(maxsize=None)
def interface_file(type_name: str, suffix: str) -> pathlib.Path | None:
    """share/<pkg>/msg/<Type><suffix> on AMENT_PREFIX_PATH (par4_msgs also from the source tree)."""
    package, _, base = normalize_type_name(type_name).split("/")
    for share in _share_dirs():
        candidate = share / package / "msg" / f"{base}{suffix}"
        if candidate.is_file():
            return candidate
    if package == "par4_msgs" and (_SOURCE_MSG_DIR / f"{base}{suffix}").is_file():
        return _SOURCE_MSG_DIR / f"{base}{suffix}"
    return None


def _field_types(text: str, package: str) -> list[str]:
    """Nested (non-primitive) field types of a .msg text, as pkg/msg/Type, in order of appearance."""
    nested = []
    for raw_line in text.splitlines():
        line = raw_line.split("#", 1)[0].strip()
        if not line:
            continue
        # Constants and default values exist only for primitive fields, so the type alone decides.
        field_type = line.split()[0]
        base = re.sub(r"\[.*\]$", "", field_type)
        base = re.sub(r"<=\d+$", "", base)
        if base in PRIMITIVE_TYPES:
            continue
        if base == "Header":
            nested.append("std_msgs/msg/Header")
        elif "/" in base:
            nested.append(normalize_type_name(base))
        else:
            nested.append(f"{package}/msg/{base}")
    return nested


@lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    path = interface_file(type_name, ".msg")
    if path is None:
        raise BagError(f"no message definition for {type_name}: share/{type_name}.msg is not on "
                       "AMENT_PREFIX_PATH (source the workspace that provides it)")
    return path.read_text(encoding="utf-8")


def _dependencies(type_name: str) -> list[str]:
    order: list[str] = []
    seen = {type_name}
    pending = [type_name]
    while pending:
        current = pending.pop(0)
        for dependency in _field_types(_msg_text(current), current.split("/")[0]):
            if dependency not in seen:
                seen.add(dependency)
                order.append(dependency)
                pending.append(dependency)
    return order


def _json_hash(type_name: str) -> str | None:
    path = interface_file(type_name, ".json")
    if path is None:
        return None
    try:
        description = json.loads(path.read_text(encoding="utf-8"))
        for entry in description.get("type_hashes", []):
            if entry.get("type_name") == type_name:
                return str(entry["hash_string"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return None


def computed_hash(type_name: str, definition: str | None = None) -> str:
    """RIHS01 of a type computed by rosbags from its ros2msg definition (independent of rosidl)."""
    from rosbags.typesys import get_typestore, Stores
    from rosbags.typesys.msg import get_types_from_msg

    definition = definition if definition is not None else message_definition(type_name)
    store = get_typestore(Stores.EMPTY)
    types = {}
    blocks = definition.split("\n" + SEPARATOR + "\n")
    types.update(get_types_from_msg(blocks[0], type_name))
    for block in blocks[1:]:
        header, _, body = block.partition("\n")
        name = normalize_type_name(header.removeprefix("MSG: ").strip())
        types.update(get_types_from_msg(body, name))
    store.register(types)
    return store.hash_rihs01(type_name)


def message_definition(type_name: str) -> str:
    """The ros2msg schema text rosbag2 writes for a type (its .msg, then each dependency's)."""
    type_name = normalize_type_name(type_name)
    parts = [_msg_text(type_name).rstrip("\n")]
    for dependency in _dependencies(type_name):
        package, _, base = dependency.split("/")
        parts.append(f"{SEPARATOR}\nMSG: {package}/{base}\n{_msg_text(dependency).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


@lru_cache(maxsize=None)
def type_info(type_name: str) -> TypeInfo:
    """Definition and hash of a message type from the installed interface packages."""
    type_name = normalize_type_name(type_name)
    definition = message_definition(type_name)
    type_hash = _json_hash(type_name) or computed_hash(type_name, definition)
    return TypeInfo(type_name, definition, type_hash, tuple(_dependencies(type_name)))
