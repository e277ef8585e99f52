"""python-can's virtual bus, made cheap enough for SYNC at 500 Hz in Python, and with send failures
on demand (the simulated drives' and the tests' bus; from sim_drive.py)."""
from __future__ import annotations

import queue
import time

import can
from can.bus import LOG as _CAN_LOG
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
        for bus_queue in self._receivers():
            all_sent = _put(bus_queue, copy, timeout) and all_sent
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def recv(self, timeout=None):
        """BusABC.recv without its per-frame bookkeeping (the master's receive thread takes 8 TPDOs a
        SYNC period): the same frames in the same order, None once `timeout` has passed; with filters
        set, or python-can's receive log on, python-can's own."""
        if self._filters is not None or _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            return super().recv(timeout)
        self._check_if_open()
        try:
            return self.queue.get(block=True, timeout=timeout)
        except queue.Empty:
            return None

    def send_frame(self, cob_id: int, data: bytes, stamp: float | None = None) -> float:
        """send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)) of a standard data
        frame, for senders in this process that have only the id and the bytes (the master, the
        simulated drives: a dozen frames a SYNC tick): receivers handled inline that take frames get
        (id, bytes, timestamp) without a Message; queues get one Message, shared, as send gives it.
        stamp: the frame's receive timestamp (wall clock) if not now: when simulated hardware that
        answers late in this process's threads would have put it on the bus. Returns sent_at. A real
        bus has no such method: its senders build can.Message frames."""
        self._check_if_open()
        self.sent_at = sent_at = time.monotonic()
        if stamp is None:
            stamp = time.time()
        if type(data) is not bytes:
            data = bytes(data)
        message = None
        all_sent = True
        for bus_queue in self._receivers():
            if type(bus_queue) is _InlineReceiver and bus_queue.frame_handler is not None:
                bus_queue.frame_handler(cob_id, data, stamp)
                continue
            if message is None:
                message = can.Message(timestamp=stamp, arbitration_id=cob_id, is_extended_id=False, data=data,
                                      channel=self.channel_id, is_rx=True)
            all_sent = _put(bus_queue, message, None) and all_sent
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")
        return sent_at

    def _receivers(self):
        """Where a frame sent on this handle goes, in order (not to its own queue unless asked)."""
        receivers = self.channel
        if self.handlers_last:
            receivers = sorted(receivers, key=lambda receiver: isinstance(receiver, _InlineReceiver))
        own = None if self.receive_own_messages else self.queue
        return (receiver for receiver in receivers if receiver is not own)


def _put(bus_queue, message, timeout) -> bool:
    try:
        bus_queue.put(message, block=True, timeout=timeout)
    except queue.Full:
        return False
    return True


class FaultableVirtualBus(FastVirtualBus):
    """A virtual bus whose sends can be made to fail (bus error injection for the master's side)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.failures_left = 0

    def fail_sends(self, count: int = 1) -> None:
        self.failures_left = count

    def send(self, msg, timeout=None):
        self._fail_if_asked()
        super().send(msg, timeout)

    def send_frame(self, cob_id: int, data: bytes, stamp: float | None = None) -> float:
        self._fail_if_asked()
        return super().send_frame(cob_id, data, stamp)

    def _fail_if_asked(self) -> None:
        if self.failures_left > 0:
            self.failures_left -= 1
            raise can.CanOperationError("injected send failure (bus error)")


class _InlineReceiver:
    """Stands in for a virtual bus's receive queue: frames are handled in the sender's thread. handler
    takes a can.Message; frame_handler, if given, (id, bytes, timestamp) of a standard data frame
    (FastVirtualBus.send_frame)."""

    def __init__(self, handler, frame_handler=None):
        self.handler = handler
        self.frame_handler = frame_handler

    def put(self, message, block=True, timeout=None):
        self.handler(message)

    def qsize(self) -> int:
        return 0
