"""What a simulated drive (sim_drive.SimulatedDrive) does when it loses its master: the heartbeat
consumer of CiA 301 and the abort connection option of CiA 402.

- 0x1016:01..04 (consumer heartbeat time): bits 23-16 the producer's node id, bits 15-0 the time in ms;
  an entry with time 0 or node id 0 (or above 127) is not used. Monitoring of a producer starts with
  its first heartbeat: before it the producer's state is unknown, so a drive booted before its master
  does not time out on it.
- Judged on the drive's own clock: off lock-step the wall clock (a drive's timer runs on whatever the
  master does, a stall of the whole bus process included); in lock-step the SYNC-counted clock the
  physics follows there (a stall pauses robot, master and drives together: nothing is lost).
- A heartbeat not received within the consumer time is a heartbeat event: EMCY 0x8130 (life guard or
  heartbeat error) with error register bits 0 and 4 (generic, communication), then the reaction 0x6007
  says: 0 none, 1 fault (the fault reaction: the quick stop ramp 0x6085, then FAULT), 2 disable voltage
  (power stage off, the brake holds), 3 quick stop (the quick stop ramp; with 0x605A = 2 then switch on
  disabled). The reaction starts where the arm was when the consumer time ran out, not where a late
  check finds it: a drive whose process was frozen beyond that time first runs its loop up to that
  instant (on its last setpoints, as a drive does while it waits), then reacts, then runs the ramp to
  rest; the setpoints are never extrapolated over the rest of the gap.
- A heartbeat heard again after the event clears the communication error (EMCY 0x0000 when no error is
  left); the reaction itself stays (a fault waits for a fault reset, a quick stop has ended disabled).

RPDO deadline monitoring (CiA 301, the event timer 0x1400+n:05 of an RPDO, in ms; 0 off) works the same
way: monitoring of an RPDO starts with its first reception after NMT start (the layouts are read then);
one not received again within its time is an RPDO timeout, EMCY 0x8250 with the communication error
bits, then the same reaction 0x6007 (this drive's choice: CiA 402 lists the heartbeat and bus-off for
0x6007; drives apply it to an RPDO timeout too, or fault). The RPDO heard again clears the error as a
heartbeat does. It is what stops a drive whose master still sends SYNC and its heartbeat but no
setpoints.

The NMT reaction to a communication error (0x1029) is not modelled: the drive keeps its NMT state.
"""
from __future__ import annotations

from typing import Callable

from . import cia402, emcy
from .cia402 import State

NMT_OPERATIONAL = 0x05  # CiA 301's code of the state (sim_drive's too): PDOs, and their deadlines, only there

CONSUMER_HEARTBEAT_TIME = 0x1016
CONSUMER_ENTRIES = 4  # 0x1016:01..04 in the simulated drive's dictionary (sim_drive_od.py)
HEARTBEAT_EVENT = 0x8130  # EMCY: life guard error or heartbeat error (CiA 301)
RPDO_TIMEOUT = 0x8250     # EMCY: RPDO timeout (CiA 301 deadline monitoring)
ERROR_GENERIC, ERROR_COMMUNICATION = 0x01, 0x10  # error register 0x1001 bits 0 and 4
ABORT_NONE, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3
# States whose motion the drive brakes itself on its quick stop ramp (its targets ignored).
RAMPING = (State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)
# s the loop runs past the ramp's end at most, for the arm to settle before the drive's state says rest
SETTLE_LIMIT = 0.5


class HeartbeatConsumer:
    """One drive's heartbeat consumer: when each monitored producer was last heard, on the drive's clock."""

    def __init__(self) -> None:
        self.heard: dict[int, float] = {}
        self.failed: set[int] = set()
        self.events = 0  # heartbeat events so far (a test's and a bench's count)

    def reset(self) -> None:
        """Boot, reset communication, or 0x1016 written: monitoring starts afresh at the next heartbeat."""
        self.heard.clear()
        self.failed.clear()

    @staticmethod
    def timeouts(drive) -> dict[int, float]:
        """{producer node id: consumer time s} from the drive's 0x1016 (cached until an object changes)."""
        derived = drive._od_cache.derived  # noqa: SLF001 (the drive's own cache, kept by its SDO server)
        value = derived.get("consumer")
        if value is None:
            value = {}
            for sub in range(1, CONSUMER_ENTRIES + 1):
                word = drive._od(CONSUMER_HEARTBEAT_TIME, sub)  # noqa: SLF001
                producer, milliseconds = (word >> 16) & 0xFF, word & 0xFFFF
                if milliseconds and 1 <= producer <= 127:
                    value[producer] = milliseconds / 1000.0
            derived["consumer"] = value
        return value

    def deadline(self, drive) -> tuple[int, float] | None:
        """(producer, when its consumer time runs out) of the first to run out, or None."""
        timeouts = self.timeouts(drive)
        first = None
        for producer, last in self.heard.items():
            timeout = timeouts.get(producer)
            if timeout is None or producer in self.failed:
                continue
            if first is None or last + timeout < first[1]:
                first = (producer, last + timeout)
        return first


class RpdoDeadlines:
    """One drive's RPDO deadline monitoring: when each RPDO with an event timer was last received, on the
    drive's clock."""

    def __init__(self) -> None:
        self.heard: dict[int, float] = {}  # COB-ID -> last reception
        self.failed: set[int] = set()
        self.events = 0
        self.last_event: tuple[int, float, float] | None = None  # (COB-ID, deadline, when found)

    def reset(self) -> None:
        """Boot, NMT start (the layouts are read again): monitoring starts at the next reception."""
        self.heard.clear()
        self.failed.clear()

    def deadline(self, drive) -> tuple[int, float] | None:
        """(COB-ID, when its event timer runs out) of the first to run out, or None."""
        first = None
        for cob_id, last in self.heard.items():
            layout = drive.rpdo_layouts.get(cob_id)
            if layout is None or not layout.deadline or cob_id in self.failed:
                continue
            if first is None or last + layout.deadline < first[1]:
                first = (cob_id, last + layout.deadline)
        return first


def before_rpdo(drive, cob_id: int, now: float, send: Callable[[int, bytes], None]) -> None:
    """An RPDO received at bus time `now`, before its values are taken: one that comes after its deadline
    without a check in between (no SYNC, no timer run: the process was frozen) is still an RPDO timeout,
    and the reaction starts before the values it brings."""
    layout = drive.rpdo_layouts.get(cob_id)
    if layout is not None and layout.deadline and cob_id not in drive.rpdo_watch.failed:
        supervise(drive, now, send)


def on_rpdo(drive, cob_id: int, now: float, send: Callable[[int, bytes], None]) -> None:
    """An RPDO received at bus time `now` (its values taken): its deadline starts again."""
    layout = drive.rpdo_layouts.get(cob_id)
    if layout is None or not layout.deadline:
        return
    watch = drive.rpdo_watch
    watch.heard[cob_id] = drive_time(drive, now)
    if cob_id in watch.failed:
        watch.failed.discard(cob_id)
        _clear_communication_error(drive, send)


def monitors_reset(drive, send: Callable[[int, bytes], None] | None) -> None:
    """The monitors started afresh (boot, NMT start): a communication error of theirs is gone with them
    (EMCY 0x0000 where none is left and `send` is given)."""
    _clear_communication_error(drive, send)


def _clear_communication_error(drive, send: Callable[[int, bytes], None] | None) -> None:
    """Every monitored producer and RPDO heard again: the communication error clears (EMCY 0x0000 when
    no error is left, unless `send` is None)."""
    if drive.master_watch.failed or drive.rpdo_watch.failed or not drive.error_register & ERROR_COMMUNICATION:
        return
    drive.error_register &= ~ERROR_COMMUNICATION
    if drive.state != State.FAULT:
        drive.error_register &= ~ERROR_GENERIC
    if drive.error_register == 0 and send is not None:
        send(0x80 + drive.node_id, emcy.encode(0x0000, 0))


def drive_time(drive, now: float) -> float:
    """The drive's own clock at bus time `now` (see the module docstring)."""
    if drive.lockstep:
        return drive.sync_count * drive.interpolation_period
    return now


def on_heartbeat(drive, producer: int, now: float, send: Callable[[int, bytes], None]) -> None:
    """A heartbeat of `producer` (another node on the bus) received at bus time `now`."""
    consumer = drive.master_watch
    if producer not in consumer.timeouts(drive):
        return
    when = drive_time(drive, now)
    if producer not in consumer.failed:
        # a heartbeat that comes after its deadline without a check in between (no SYNC, no timer run:
        # the process was frozen) is still an event: the drive's timer ran out before it came
        supervise(drive, now, send)
    consumer.heard[producer] = when
    if producer in consumer.failed:
        consumer.failed.discard(producer)
        _clear_communication_error(drive, send)


def supervise(drive, now: float, send: Callable[[int, bytes], None]) -> None:
    """The consumer's timer at bus time `now` (each SYNC, each run of the drives' timer thread), and the
    ramp of a reaction under way when no SYNC drives the loop (the master gone)."""
    when = drive_time(drive, now)
    deadline = drive.master_watch.deadline(drive)
    rpdo_deadline = drive.rpdo_watch.deadline(drive) if drive.nmt_state == NMT_OPERATIONAL else None
    if deadline is not None and when > deadline[1] and (rpdo_deadline is None or deadline[1] <= rpdo_deadline[1]):
        producer, at = deadline
        lose_master(drive, producer, at if not drive.lockstep else now, now, send)
    elif rpdo_deadline is not None and when > rpdo_deadline[1]:
        cob_id, at = rpdo_deadline
        drive.rpdo_watch.failed.add(cob_id)
        drive.rpdo_watch.events += 1
        drive.rpdo_watch.last_event = (cob_id, at, when)  # (deadline, found: the drive's clock)
        communication_event(drive, RPDO_TIMEOUT, at if not drive.lockstep else now, now, send)
    elif drive.master_lost and drive.state in RAMPING and not drive.lockstep and drive.last_sync_time is not None \
            and now - drive.last_sync_time > drive.interpolation_period:
        run_reaction(drive, now)


def lose_master(drive, producer: int, at: float, now: float, send: Callable[[int, bytes], None]) -> None:
    """The heartbeat event of `producer` whose consumer time ran out at `at` (the drive's clock), found at
    `now`: the loop up to `at`, EMCY 0x8130, the reaction of 0x6007, then its ramp up to `now`."""
    consumer = drive.master_watch
    consumer.failed.add(producer)
    consumer.events += 1
    communication_event(drive, HEARTBEAT_EVENT, at, now, send)


def communication_event(drive, code: int, at: float, now: float, send: Callable[[int, bytes], None]) -> None:
    """A communication error `code` (heartbeat event, RPDO timeout) that happened at `at` (the drive's
    clock), found at `now`: the loop up to `at`, the EMCY, the reaction of 0x6007, then its ramp up to `now`.
    One communication error at a time: another monitor that runs out while one's failure stands (a
    frozen master: its heartbeat, then its RPDOs) adds nothing, the reaction under way runs on. (Judged on
    the monitors' failures, which the caller has just added to: not on the error register's bit, which
    a reset of the monitors may leave set.)"""
    if len(drive.master_watch.failed) + len(drive.rpdo_watch.failed) > 1:
        return
    if not drive.lockstep:
        drive.advance_physics(at)  # the last setpoints up to the instant the timer ran out
    drive.error_register |= ERROR_GENERIC | ERROR_COMMUNICATION
    drive.last_emcy_code = code
    send(0x80 + drive.node_id, emcy.encode(code, drive.error_register))
    action = drive._od(cia402.ABORT_CONNECTION_OPTION)  # noqa: SLF001
    moving = drive.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
    if action == ABORT_FAULT:
        drive.master_lost = True
        if moving:
            ramp_from = drive.quick_stop_velocity if drive.state == State.QUICK_STOP_ACTIVE else drive.qd
            drive.state = State.FAULT_REACTION_ACTIVE
            drive.quick_stop_velocity = ramp_from
        elif drive.state != State.FAULT:
            drive.state = State.FAULT
            drive._brake()  # noqa: SLF001
    elif action == ABORT_DISABLE_VOLTAGE and drive.state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                                               State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
        drive.state = State.SWITCH_ON_DISABLED
        drive._brake()  # noqa: SLF001
    elif action == ABORT_QUICK_STOP and drive.state == State.OPERATION_ENABLED:
        drive.master_lost = True
        drive.state = State.QUICK_STOP_ACTIVE
        drive.quick_stop_velocity = drive.qd
    if drive.ip_active and drive.state != State.OPERATION_ENABLED:
        drive._set_ip_active(False)  # noqa: SLF001 (the buffer's records belong to the motion that ended)
    drive._steady_controlword = None  # noqa: SLF001 (the state changed under the master's last word)
    if not drive.lockstep:
        run_reaction(drive, now)


def run_reaction(drive, now: float) -> None:
    """The reaction's ramp on the drive's clock up to `now` (or to rest, and the state after it)."""
    from .sim_drive_loop import INTERNAL_RATE_HZ  # (sim_drive_loop imports this module)

    period, step = drive.interpolation_period, 1.0 / INTERNAL_RATE_HZ
    if drive.physics_time is None:
        drive.physics_time = now
    limit = drive.physics_time + abs(drive.quick_stop_velocity) / drive._quick_stop_deceleration() + SETTLE_LIMIT  # noqa: SLF001
    end = min(now, limit)
    while drive.state in RAMPING and end - drive.physics_time > step - 1e-9:
        drive.advance_physics(min(drive.physics_time + period, end))
        end_of_ramp(drive)
    if drive.state not in RAMPING:
        drive.physics_time = max(drive.physics_time, now)  # at rest, braked: the loop holds


def end_of_ramp(drive) -> None:
    """A ramp that has brought the arm to rest: quick stop option 2 ends switch on disabled, the fault
    reaction in FAULT; either way the brake then holds."""
    if drive.state in RAMPING and drive.quick_stop_velocity == 0.0 and abs(drive.qd) < 1e-3:
        drive.state = State.SWITCH_ON_DISABLED if drive.state == State.QUICK_STOP_ACTIVE else State.FAULT
        drive.master_lost = False
        drive._brake()  # noqa: SLF001
