"""SYNC sent by a periodic task instead of the master's SYNC thread (can.yaml sync_source: kernel).

A mixin of DriveMaster (par4_ros.drives.master), beside StreamingMixin's SYNC loop. Why: with
drive_mode ip_buffered the drives hold ip_buffer_lead of records, so the RPDOs no longer have to follow
each SYNC within its period; what still has to be on time is the SYNC itself, to which the drives'
interpolation clocks lock. On SocketCAN python-can's `send_periodic` hands the frame to the kernel's
broadcast manager (CAN_BCM): the SYNC cadence then no longer depends on this process being scheduled.
On the virtual bus (the tests, the simulated drives) python-can sends it from a thread of its own in
this process: the same interface and the same master, but no immunity (the thread stalls with us).

How the master works with it:
- Each SYNC's time is the time of the SYNC frame received back (SocketCAN: the BCM socket's frames
  reach the master's raw socket by the interface's local loopback, on by default, stamped by the
  kernel; the virtual bus: a second handle on the channel sends it). The receive thread counts the
  tick and stamps it before the TPDOs that answer it (frames come in order), so TPDOs stay paired with
  their SYNC as with the master's own SYNC.
- The SYNC thread becomes a refill loop, woken by those SYNCs: safety checks, the master's heartbeat,
  then every record up to the lead (buffered_stream.py). SYNCs it did not get to (a stall of this
  process) are missed periods as in the master's own loop: covered by the buffers up to the lead,
  beyond lead plus extrapolation a quick stop.
- SYNC runs on through a quick stop, a halt and a fault, as the master's own: the drives take their
  (synchronous) quick-stop RPDOs and answer with TPDOs only at a SYNC. stop_sync (close, reboot) stops
  the periodic task first; the refill loop stops it too if it ends for any reason; and a bus process
  that dies closes its sockets, which ends a BCM task in the kernel (python-can's thread dies with the
  process). A refill loop that stops while the process lives stops the master's heartbeat, on which
  the drives stop themselves (0x1016).
- No SYNC back for longer than the buffers cover mid-motion (or 0.5 s otherwise): quick stop.
"""
from __future__ import annotations

import os
import sys
import threading
from typing import Optional

import can

from ..config import ConfigError
from .status import Mode
from .streaming import SYNC_COB_ID
from .virtual_bus import FastVirtualBus

SYNC_SOURCES = ("master", "kernel")
KERNEL_SYNC_INTERFACES = ("socketcan", "virtual")  # socketcan: CAN_BCM; virtual: python-can's thread (tests)
SYNC_LOST_IDLE = 0.5  # s without a SYNC back, not moving, before the master calls SYNC lost


def check_sync_source(config) -> None:
    """One-line errors for sync_source (BridgeConfig.from_parameters)."""
    if config.sync_source not in SYNC_SOURCES:
        raise ConfigError(f"sync_source: expected one of {', '.join(SYNC_SOURCES)}, got '{config.sync_source}'")
    if config.sync_source != "kernel":
        return
    if config.drive_mode != "ip_buffered":
        raise ConfigError("sync_source: kernel needs drive_mode: ip_buffered (in csp every RPDO must still "
                          "follow its SYNC within the period, from Python: a SYNC sent by the kernel gains nothing)")
    if config.interface not in KERNEL_SYNC_INTERFACES:
        raise ConfigError(f"sync_source: kernel needs interface socketcan (the kernel's broadcast manager) or "
                          f"virtual (python-can's thread, for tests), got '{config.interface}'")


class SyncSenderVirtualBus(FastVirtualBus):
    """The virtual bus handle the periodic SYNC goes out on: the master's own handle receives it as it
    would from another node (python-can's virtual bus gives a handle none of its own frames)."""

    handlers_last = True


class KernelSyncMixin:
    """DriveMaster's SYNC from a periodic task and the refill loop that follows it."""

    _sync_task: Optional[can.broadcastmanager.CyclicSendTaskABC] = None
    _sync_task_bus: Optional[can.BusABC] = None
    _sync_arrived: Optional[threading.Event] = None
    sync_sender = ""  # what sends SYNC with sync_source kernel (for the log and tests)

    @property
    def kernel_sync(self) -> bool:
        return self.config.sync_source == "kernel"

    def _start_periodic_sync(self) -> None:
        if self.config.interface == "socketcan":
            # python-can's socketcan bus opens a CAN_BCM socket for the task: the kernel sends each SYNC.
            bus, sender = self.bus, "the kernel's broadcast manager (SocketCAN CAN_BCM)"
        else:
            bus = SyncSenderVirtualBus(channel=getattr(self.bus, "channel_id", self.config.channel))
            sender = ("python-can's cyclic thread in this process (virtual bus: no kernel, so no immunity from "
                      "this process's scheduling)")
        message = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
        try:
            task = bus.send_periodic(message, self.config.sync_period)
        except Exception:
            if bus is not self.bus:
                bus.shutdown()
            raise
        with self.lock:
            self._sync_task, self._sync_task_bus, self.sync_sender = task, bus, sender
            self._event(f"SYNC every {1e3 * self.config.sync_period:g} ms sent by {sender}")
        # (a line of its own on stderr, which the node's output shows: the set-up check of a robot PC)
        print(f"[can_bridge bus process {os.getpid()}] SYNC every {1e3 * self.config.sync_period:g} ms sent by "
              f"{sender}", file=sys.stderr, flush=True)

    def _stop_periodic_sync(self) -> None:
        """Stop the periodic SYNC (any thread, any number of times)."""
        if self._sync_task is None and self._sync_task_bus is None:
            return  # (master mode, or stopped already: no wait for the lock a joining caller may hold)
        with self.lock:
            task, bus = self._sync_task, self._sync_task_bus
            self._sync_task = self._sync_task_bus = None
        if task is not None:
            try:
                task.stop()
            except Exception:  # a bus already gone took the task with it
                pass
            thread = getattr(task, "thread", None)  # python-can's cyclic thread: out of its send first
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=1.0)
            with self.lock:
                self._event("periodic SYNC stopped")
        if bus is not None and bus is not self.bus:
            bus.shutdown()

    def _on_sync_frame(self, received: float) -> None:
        """A SYNC received back (receive thread): its tick and time, before the TPDOs answering it."""
        with self.lock:
            self._tick += 1
            self.stats.ticks += 1
            self._sync_stamps.append((received, self._tick))
            self._sync_delays.append((self._tick, self.player.stream_delay))
        arrived = self._sync_arrived
        if arrived is not None:
            arrived.set()

    def _refill_loop(self) -> None:
        self._sync_thread_setup()
        period, stop = self.config.sync_period, self._sync_stop
        arrived = self._sync_arrived = threading.Event()
        with self.lock:
            last_tick, last_stamp = self._tick, None
        try:
            self._start_periodic_sync()
        except Exception as error:
            self.fault(f"periodic SYNC could not start: {error!r}")
            return
        silent_since, lost = self.clock(), False
        try:
            while not stop.is_set():
                arrived.wait(period)  # woken by each SYNC; the timeout watches for SYNCs that stop coming
                arrived.clear()
                now = self.clock()
                with self.lock:
                    tick = self._tick
                    if tick == last_tick:
                        moving = self.mode == Mode.ENABLED and self.player.continuing(now)
                        limit = self.record_lead + self.config.extrapolation_time + period if moving else SYNC_LOST_IDLE
                        if not lost and now - silent_since > limit:
                            lost = True
                            self._latch(f"no SYNC received back for {1e3 * (now - silent_since):.0f} ms (sent by "
                                        f"{self.sync_sender}): quick stop")
                        continue
                    stamp = self._sync_stamps[-1][0]
                    skipped = tick - last_tick - 1 if last_stamp is not None else 0
                    if skipped > 0:
                        # SYNCs went out that this loop did not refill after (a stall of this process)
                        self._stall_spans.append((last_stamp + period, stamp))
                        self.stats.stalls.append(skipped * period)
                        self._missed(skipped, last_stamp + period)
                        self.stats.missed_periods += skipped
                    self.stats.lateness.append(max(0.0, now - stamp))  # the refill's delay after its SYNC
                    for cause in self._present_causes(now):
                        self._latch(cause)
                last_tick, last_stamp, silent_since, lost = tick, stamp, stamp, False
                try:
                    self._after_sync(stamp, stamp + 2 * period, stamp)
                except Exception as error:  # never let the loop die: stop the drives instead
                    self.fault(f"internal error in the refill loop: {error!r}")
                self._after_tick_collection()
        finally:
            self._stop_periodic_sync()
