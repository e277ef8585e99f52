"""python-can's virtual bus, made cheap enough for SYNC at 500 Hz in Python, and with send failures
on demand (the simulated drives' and the tests' bus; from sim_drive.py)."""
from __future__ import annotations

import queue
import time

import can
from can.interfaces.virtual import VirtualBus


class FastVirtualBus(VirtualBus):
    """python-can's virtual bus without its per-receiver deepcopy (about 60 us a frame here, which
    alone would eat a core at 1 kHz): one fresh Message per send, shared by all receivers, who must
    treat it as read-only. Interoperates with plain VirtualBus instances on the same channel. Its
    receive queue is a queue.SimpleQueue (unbounded, as python-can's default): a put costs a fraction
    of a queue.Queue's, and a SYNC tick puts a dozen frames."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if not kwargs.get("rx_queue_size"):
            from can.interfaces.virtual import channels_lock
            with channels_lock:
                fast = queue.SimpleQueue()
                self.channel[self.channel.index(self.queue)] = fast
                self.queue = fast

    sent_at: float | None = None  # monotonic time of the latest send, as the frame went on the bus
    # Receive queues get the frame before the receivers handling it inline (simulated drives, which
    # answer a SYNC at once): a SYNC sent by a periodic task reaches the master's queue before the TPDOs
    # answering it, as on a bus, where every node sees a frame at once and the answers follow it.
    handlers_last = False

    def send(self, msg, timeout=None):
        self._check_if_open()
        self.sent_at = time.monotonic()
        if type(msg.data) is bytearray and msg.channel is None:
            # The sender's own fresh Message (ours and canopen's make one per frame): stamped and passed
            # on as it is, without the copy (a dozen frames a SYNC tick).
            copy = msg
            copy.timestamp, copy.channel, copy.is_rx = time.time(), self.channel_id, True
        else:
            copy = can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id,
                               is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                               is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=bytes(msg.data),
                               channel=self.channel_id, is_rx=True)
        all_sent = True
        receivers = self.channel
        if self.handlers_last:
            receivers = sorted(receivers, key=lambda receiver: isinstance(receiver, _InlineReceiver))
        for bus_queue in receivers:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


class FaultableVirtualBus(FastVirtualBus):
    """A virtual bus whose sends can be made to fail (bus error injection for the master's side)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.failures_left = 0

    def fail_sends(self, count: int = 1) -> None:
        self.failures_left = count

    def send(self, msg, timeout=None):
        if self.failures_left > 0:
            self.failures_left -= 1
            raise can.CanOperationError("injected send failure (bus error)")
        super().send(msg, timeout)


class _InlineReceiver:
    """Stands in for a virtual bus's receive queue: frames are handled in the sender's thread."""

    def __init__(self, handler):
        self.handler = handler

    def put(self, message, block=True, timeout=None):
        self.handler(message)

    def qsize(self) -> int:
        return 0
