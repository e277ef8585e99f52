"""Serve the services of one node from a thread of its own, with less work per request than an executor.

rclpy's executors rebuild their wait set on every wake-up, wrap each callback in a task and wake twice
per request (the task triggers the executor's guard condition). On this machine that costs a service
about 70 us of latency and half the server's CPU per request. A node that carries only services needs
none of it: `ServiceLoop` waits on those services with one wait set, takes each request and answers it
directly, in arrival order.

The loop uses the wait-set binding that rclpy's own modules use (rclpy.wait_for_message, the executors).
If that binding is not there (another rclpy), it falls back to a SingleThreadedExecutor: same behaviour,
higher latency.
"""
from __future__ import annotations

import contextlib
import threading
import traceback

from rclpy.event_handler import EventHandler
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.node import Node

try:
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    _WAIT_SET = getattr(_rclpy, "WaitSet", None)
except ImportError:  # pragma: no cover - another rclpy layout
    _WAIT_SET = None

# Wake-ups to re-check the stop flag even if no guard condition fires (a lost wake-up costs at most this).
_RECHECK_NS = 500_000_000


def direct_loop_available() -> bool:
    return _WAIT_SET is not None


class ServiceLoop:
    """Serves every service `node` has at start(); the node must carry nothing else that needs spinning
    (subscriptions, timers, clients, waitables): those would never run, so start() refuses them. The QoS
    event handlers rclpy gives every publisher (here /parameter_events') are left out: they only log."""

    def __init__(self, node: Node, direct: bool = True):
        self.node = node
        self.direct = direct and direct_loop_available()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._executor: SingleThreadedExecutor | None = None
        self._wake = GuardCondition(None, None, context=node.context)
        self.requests_served = 0
        self.callback_errors = 0

    def start(self) -> "ServiceLoop":
        others = [kind for kind, entities in (("subscriptions", self.node.subscriptions),
                                              ("timers", self.node.timers), ("clients", self.node.clients),
                                              ("waitables", [w for w in self.node.waitables
                                                             if not isinstance(w, EventHandler)]))
                  if list(entities)]
        if others:
            raise ValueError(f"ServiceLoop serves services only; node '{self.node.get_name()}' also has "
                             f"{', '.join(others)}")
        if self.direct:
            target = self._serve
        else:
            self._executor = SingleThreadedExecutor(context=self.node.context)
            self._executor.add_node(self.node)
            target = self._spin
        self.node.context.on_shutdown(self._on_shutdown)
        self._thread = threading.Thread(target=target, name=f"serve {self.node.get_name()}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._on_shutdown()
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=timeout)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        if not self.running():
            with contextlib.suppress(Exception):  # already gone with its context
                self._wake.destroy()

    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _on_shutdown(self) -> None:
        self._stop.set()
        with contextlib.suppress(Exception):  # already destroyed, or the context is gone
            self._wake.trigger()

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException, KeyboardInterrupt):
            self._executor.spin()

    def _serve(self) -> None:
        context = self.node.context
        services = list(self.node.services)
        wait_set = _WAIT_SET(0, 1, 0, 0, len(services), 0, context.handle)
        by_pointer = {service.handle.pointer: service for service in services}
        with contextlib.ExitStack() as handles:
            # Hold every handle for the loop's life: none can be destroyed under the wait set.
            for service in services:
                handles.enter_context(service.handle)
            handles.enter_context(self._wake.handle)
            while not self._stop.is_set() and context.ok():
                wait_set.clear_entities()
                for service in services:
                    wait_set.add_service(service.handle)
                wait_set.add_guard_condition(self._wake.handle)
                try:
                    wait_set.wait(_RECHECK_NS)
                except Exception:  # the context went down while waiting: that is a stop
                    if self._stop.is_set() or not context.ok():
                        break
                    raise
                for pointer in wait_set.get_ready_entities("service"):
                    self._answer_all(by_pointer[pointer])

    def _answer_all(self, service) -> None:
        request_type, response_type = service.srv_type.Request, service.srv_type.Response
        while True:
            request, header = service.handle.service_take_request(request_type) or (None, None)
            if header is None:
                return
            try:
                response = service.callback(request, response_type())
            except Exception:  # noqa: BLE001 - a failing callback must not end the loop or leave a client waiting
                self.callback_errors += 1
                self.node.get_logger().error(f"service {service.srv_name} failed; answering with an empty "
                                             f"response:\n{traceback.format_exc()}")
                response = response_type()
            service.send_response(response, header)
            self.requests_served += 1
