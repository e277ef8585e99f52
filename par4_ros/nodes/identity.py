"""Who sent it: the node behind a message, a service request or an action goal, from the ROS graph.

rclpy 7.1 (Jazzy) gives neither the publisher's GID with a message (its message info lacks
`publisher_gid`) nor the client's GUID with a request (its rmw_request_id_t shows only the sequence
number), although rcl has both. This module gets them:

- `IdentifiedSubscription`: a subscription (a Waitable, so any executor serves it) whose callback gets
  `(message, info)` with `info['publisher_gid']`, taken with rcl_take_serialized_message through ctypes;
- `request_writer_guid(header)`: the writer GUID inside a request header that rclpy took (the header
  object wraps the rmw struct; the bytes are read from it and checked against the sequence number
  rclpy does show, so a different layout gives None, never a wrong identity);
- `IdentifiedService`: a service (a Waitable) whose callback gets `(request, response, header)`;
- `IdentifiedActionServer`: an ActionServer whose goal callback can ask `caller_of(goal)`.

A GUID is mapped to a node through the graph: a client's request writer is a publisher of the DDS
topic `rq/<service>Request`, its reply reader a subscription of `rr/<service>Reply` (rmw_fastrtps puts
the reader's GUID into the header), and the graph names the node of each endpoint. A node name is what
the caller says it is: SROS2 (config/sros2/) authenticates it.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
import traceback
from typing import Any, Callable

from rclpy.action import ActionServer
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_services_default
from rclpy.serialization import deserialize_message
from rclpy.type_support import check_is_valid_msg_type, check_is_valid_srv_type
from rclpy.waitable import NumberOfEntities, Waitable

from ..command_source import GRAPH_CATCH_UP_S, UNKNOWN_NODE_NAME, node_fqn, normalize_gid, same_gid, wait_until_named
from .direct_loop import TakenAndDropped

# pybind11 keeps a simple C++ object's address right after the Python object header.
_PYBIND_VALUE_OFFSET = 16 if ctypes.sizeof(ctypes.c_void_p) == 8 else 8


class _RequestId(ctypes.Structure):  # rmw_request_id_t
    _fields_ = [("writer_guid", ctypes.c_uint8 * 16), ("sequence_number", ctypes.c_int64)]


class _ServiceInfo(ctypes.Structure):  # rmw_service_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("request_id", _RequestId)]


def request_writer_guid(header: Any) -> bytes | None:
    """The client's GUID in a request header rclpy took (rmw_service_info_t or rmw_request_id_t),
    None if there is none or the wrapped struct does not check out against what rclpy shows."""
    if header is None:
        return None
    try:
        address = ctypes.c_void_p.from_address(id(header) + _PYBIND_VALUE_OFFSET).value
        if not address:
            return None
        if isinstance(header, _rclpy.rmw_service_info_t):
            info = _ServiceInfo.from_address(address)
            if info.source_timestamp != header.source_timestamp:
                return None
            request_id, expected = info.request_id, header.request_id.sequence_number
        elif isinstance(header, _rclpy.rmw_request_id_t):
            request_id, expected = _RequestId.from_address(address), header.sequence_number
        else:
            return None
        if request_id.sequence_number != expected:
            return None
        guid = bytes(request_id.writer_guid)
    except (AttributeError, TypeError, ValueError):
        return None
    return guid if any(guid) else None


def caller_node(node: Node, service_name: str, guid: bytes | None) -> str | None:
    """The fully qualified name of the node whose client sent a request to `service_name` (a fully
    qualified service name), or None if the graph does not know that GUID (yet)."""
    if guid is None:
        return None
    for getter, topic in ((node.get_subscriptions_info_by_topic, f"rr{service_name}Reply"),
                          (node.get_publishers_info_by_topic, f"rq{service_name}Request")):
        try:
            endpoints = getter(topic, no_mangle=True)
        except Exception:  # noqa: BLE001 - a graph query must never fail a request
            continue
        for endpoint in endpoints:
            if same_gid(guid, normalize_gid(endpoint.endpoint_gid)):
                return node_fqn(endpoint.node_name, endpoint.node_namespace)
    return None


def describe_caller(caller: str | None, guid: bytes | None) -> str:
    if caller is not None:
        return caller
    if guid is None:
        return "an unidentified caller (no client GUID in the request)"
    return f"an unidentified caller (client {guid.hex()} not in the ROS graph)"


def identify(node: Node, service_name: str, header: Any) -> tuple[str | None, str]:
    """(fully qualified caller node or None, text for the log) of a request header.

    A client that calls at once after it was created can reach us before the graph names its node:
    its endpoint is known with node name _NODE_NAME_UNKNOWN_ (the node names come on a topic of their
    own), or not at all. That is waited out for up to GRAPH_CATCH_UP_S, so a caller that `callers.*`
    admits is not refused for being quick."""
    guid = request_writer_guid(header)
    found: list[str | None] = [None]

    def look_up() -> None:
        caller = caller_node(node, service_name, guid)
        found[0] = None if caller is not None and UNKNOWN_NODE_NAME in caller else caller
    if guid is None:
        return None, describe_caller(None, guid)
    wait_until_named(lambda: found[0] is not None, look_up, GRAPH_CATCH_UP_S)
    return found[0], describe_caller(found[0], guid)


class _OneEntity(Waitable):
    """A Waitable around one rcl subscription or service `handle` of `node` (`kind`: the wait-set
    entity type): what any executor, and DirectLoop, needs to serve it."""

    kind = ""

    def __init__(self, node: Node, handle, callback_group) -> None:
        super().__init__(callback_group or node.default_callback_group)
        self.handle = handle
        self._index = None
        self._ready = False
        self._node = node
        node.add_waitable(self)

    def __enter__(self):
        self.handle.__enter__()

    def __exit__(self, *exc_info):
        self.handle.__exit__(*exc_info)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1) if self.kind == "subscription" else NumberOfEntities(num_services=1)

    def add_to_wait_set(self, wait_set) -> None:
        add = wait_set.add_subscription if self.kind == "subscription" else wait_set.add_service
        self._index = add(self.handle)

    def is_ready(self, wait_set) -> bool:
        if self._index is not None and wait_set.is_ready(self.kind, self._index):
            self._ready = True
        return self._ready

    def take_data(self):
        self._ready = False
        return self.take()

    def take(self):
        raise NotImplementedError

    def destroy(self) -> None:
        with contextlib.suppress(ValueError):
            self._node.remove_waitable(self)
        self.handle.destroy_when_not_in_use()


class IdentifiedService(_OneEntity):
    """A service whose callback is `callback(request, response, header) -> response`; `identify(node,
    service.name, header)` names the caller. Served by any executor (it is a Waitable)."""

    kind = "service"

    def __init__(self, node: Node, srv_type, name: str, callback: Callable, callback_group=None,
                 qos: QoSProfile = qos_profile_services_default):
        check_is_valid_srv_type(srv_type)
        self.srv_type = srv_type
        self.callback = callback
        with node.handle:
            handle = _rclpy.Service(node.handle, srv_type, name, qos.get_c_qos_profile())
        super().__init__(node, handle, callback_group)
        self.name = self.handle.name

    def take(self):
        with self.handle:
            return self.handle.service_take_request(self.srv_type.Request)

    async def execute(self, taken):
        request, header = taken if taken is not None else (None, None)
        if header is None:
            return
        try:
            response = self.callback(request, self.srv_type.Response(), header)
        except Exception:  # noqa: BLE001 - a client must get an answer, whatever happened
            self._node.get_logger().error(f"service {self.name} failed; answering with an empty response:\n"
                                          f"{traceback.format_exc()}")
            response = self.srv_type.Response()
        with self.handle:
            self.handle.service_send_response(response, header.request_id)


class IdentifiedActionServer(ActionServer):
    """An ActionServer whose goal callback can learn who sent the goal: `caller_of(goal)`; the caller
    of the latest cancel request is in `last_cancel_caller`."""

    def __init__(self, node: Node, action_type, action_name: str, *args, **kwargs):
        self._par4_headers: dict[int, Any] = {}
        self._par4_lock = threading.Lock()
        self._par4_node = node
        self.last_cancel_caller = ""
        super().__init__(node, action_type, action_name, *args, **kwargs)
        self.resolved_name = node.resolve_service_name(action_name)

    def take_data(self):
        data = super().take_data()
        goal = data.get("goal") if data else None
        if goal is not None:
            header, request = goal
            with self._par4_lock:
                self._par4_headers[id(request.goal)] = header
                while len(self._par4_headers) > 64:  # goals never asked about (no goal callback)
                    self._par4_headers.pop(next(iter(self._par4_headers)))
        cancel = data.get("cancel") if data else None
        if cancel is not None:
            self.last_cancel_caller = identify(self._par4_node, f"{self.resolved_name}/_action/cancel_goal", cancel[0])[1]
        return data

    def caller_of(self, goal) -> tuple[str | None, str]:
        """(fully qualified node name or None, text for the log) of the client that sent `goal`."""
        with self._par4_lock:
            header = self._par4_headers.pop(id(goal), None)
        return identify(self._par4_node, f"{self.resolved_name}/_action/send_goal", header)


# ------------------------------------------------------------------------------------------------
# Messages with their publisher's GID

class _RmwGid(ctypes.Structure):
    _fields_ = [("implementation_identifier", ctypes.c_char_p), ("data", ctypes.c_uint8 * 16)]


class _RmwMessageInfo(ctypes.Structure):
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64), ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _RmwGid), ("from_intra_process", ctypes.c_bool)]


class _Allocator(ctypes.Structure):
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p), ("reallocate", ctypes.c_void_p),
                ("zero_allocate", ctypes.c_void_p), ("state", ctypes.c_void_p)]


class _Uint8Array(ctypes.Structure):
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


_RCL_RET_OK = 0
_RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


def _load_rcl():
    """librcl and librcutils as the running rclpy loaded them (the venv's lib, or /opt/ros/<distro>/lib).

    Loaded as PyDLL: their functions are called with the interpreter lock held. Each function used here
    returns at once (a take copies a message the middleware already has, or finds none), and a call through
    CDLL hands the lock to any other thread that waits for it, then waits to get it back: behind a busy
    thread that is up to the switch interval (5 ms) in the middle of taking a trajectory (LAT5)."""
    libraries = []
    for name in ("librcl.so", "librcutils.so"):
        candidates = [name]
        for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) + [sys.prefix]:
            if prefix:
                candidates.insert(0, os.path.join(prefix, "lib", name))
        for candidate in candidates:
            try:
                libraries.append(ctypes.PyDLL(candidate))
                break
            except OSError:
                continue
        else:
            raise OSError(f"{name} not found (looked in AMENT_PREFIX_PATH and {sys.prefix}/lib)")
    rcl, rcutils = libraries
    rcl.rcl_take_serialized_message.restype = ctypes.c_int32
    rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Uint8Array),
                                                ctypes.POINTER(_RmwMessageInfo), ctypes.c_void_p]
    rcutils.rcutils_get_default_allocator.restype = _Allocator
    rcutils.rcutils_uint8_array_init.restype = ctypes.c_int32
    rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_Uint8Array), ctypes.c_size_t,
                                                 ctypes.POINTER(_Allocator)]
    rcutils.rcutils_uint8_array_fini.restype = ctypes.c_int32
    rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_Uint8Array)]
    return rcl, rcutils


class IdentifiedSubscription(_OneEntity):
    """A subscription whose callback gets `(message, info)` with `info['publisher_gid']` (bytes).

    rclpy 7.1 (Jazzy) leaves the publisher's GID out of the message info it gives subscription
    callbacks, although rcl takes it with every message. This takes each message as rcl does
    (rcl_take_serialized_message, through ctypes: the message info with it) and deserialises it with
    rclpy. It is a Waitable, so every executor (and DirectLoop) serves it; the subscription is the
    node's own in the ROS graph like any other.
    """

    kind = "subscription"
    _libraries = None

    def __init__(self, node: Node, msg_type, topic: str, callback: Callable, qos: QoSProfile | int,
                 callback_group=None, admit: Callable[[dict], Any] | None = None,
                 refused: Callable[[bytes, dict], None] | None = None):
        """`admit(info)`: asked before the message is deserialised (a 425-point trajectory takes 10-19 ms);
        None drops the message unread, anything else is passed on as `info['admitted']`. `refused(data,
        info)`: told of each message dropped so (its CDR bytes, undeserialised), to answer it."""
        if IdentifiedSubscription._libraries is None:
            IdentifiedSubscription._libraries = _load_rcl()
        self._rcl, self._rcutils = IdentifiedSubscription._libraries
        if isinstance(qos, int):
            qos = QoSProfile(depth=qos)
        check_is_valid_msg_type(msg_type)  # also loads its type support
        self.msg_type = msg_type
        self.callback = callback
        self.admit = admit
        self.refused = refused
        with node.handle:
            handle = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self.topic_name = handle.get_topic_name()
        self._buffer = _Uint8Array()
        allocator = self._rcutils.rcutils_get_default_allocator()
        if self._rcutils.rcutils_uint8_array_init(ctypes.byref(self._buffer), 4096, ctypes.byref(allocator)) != 0:
            raise MemoryError("cannot allocate the serialized message buffer")
        self._take_lock = threading.Lock()
        super().__init__(node, handle, callback_group)

    async def execute(self, taken):
        if taken is not None:
            self.callback(*taken)

    # -- taking -----------------------------------------------------------------------------------
    def take(self) -> tuple[Any, dict] | None:
        """(message, info) of the next message, None if there is none."""
        info = _RmwMessageInfo()
        with self._take_lock, self.handle:
            ret = self._rcl.rcl_take_serialized_message(ctypes.c_void_p(self.handle.pointer),
                                                        ctypes.byref(self._buffer), ctypes.byref(info), None)
            if ret == _RCL_RET_SUBSCRIPTION_TAKE_FAILED:
                return None
            if ret != _RCL_RET_OK:
                raise RuntimeError(f"rcl_take_serialized_message on {self.topic_name} failed ({ret})")
            data = ctypes.string_at(self._buffer.buffer, self._buffer.buffer_length)
        taken = {"source_timestamp": info.source_timestamp, "received_timestamp": info.received_timestamp,
                 "publication_sequence_number": info.publication_sequence_number,
                 "publisher_gid": bytes(info.publisher_gid.data), "from_intra_process": bool(info.from_intra_process)}
        try:  # the message is taken: what fails from here on loses it
            if self.admit is not None:
                taken["admitted"] = self.admit(taken)
                if taken["admitted"] is None:
                    if self.refused is not None:
                        self.refused(data, taken)
                    return None
            return deserialize_message(data, self.msg_type), taken
        except Exception as error:  # noqa: BLE001 - told apart from an rcl take error (that one is retried)
            raise TakenAndDropped(f"a message taken on {self.topic_name} could not be handed on "
                                  f"({type(error).__name__}: {error})") from error

    def destroy(self) -> None:
        super().destroy()
        with self._take_lock:
            if self._buffer.buffer:
                self._rcutils.rcutils_uint8_array_fini(ctypes.byref(self._buffer))
                self._buffer.buffer = None
