"""can_bridge's /diagnostics statuses (diagnostic_msgs/DiagnosticStatus) from the bus process's snapshot:
one per drive, one for the bus, one for the command sources. Pure message building; the node asks
for the snapshot and publishes."""
from __future__ import annotations

import math
from typing import NamedTuple

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from ..drives.status import Mode


class StatusNames(NamedTuple):
    """The node's fully qualified name without the leading slash (as diagnostic_updater prefixes its
    statuses) and the bus's interface:channel, so two robots' statuses never read alike."""
    prefix: str
    bus_id: str


def _values(pairs) -> list[KeyValue]:
    return [KeyValue(key=key, value=str(value)) for key, value in pairs]


def bus_gone_status(where: StatusNames, error: str) -> DiagnosticStatus:
    """The bus status while the bus process does not answer (or has ended)."""
    return DiagnosticStatus(name=f"{where.prefix}: bus", hardware_id=f"{where.prefix} {where.bus_id}",
                            level=DiagnosticStatus.ERROR, message=error)


def drive_statuses(where: StatusNames, snapshot: dict) -> list[DiagnosticStatus]:
    faults = snapshot["faults"]
    statuses = []
    for k, (drive, alive) in enumerate(zip(snapshot["drives"], snapshot["heartbeat_ok"])):
        status = DiagnosticStatus(name=f"{where.prefix}: drive {drive.node_id} ({drive.joint_name})",
                                  hardware_id=f"{where.prefix} {where.bus_id} canopen node {drive.node_id}")
        own = [f for f in faults if f.startswith(f"drive {drive.node_id} ")]
        if own or drive.state.name in ("FAULT", "FAULT_REACTION_ACTIVE"):
            status.level, status.message = DiagnosticStatus.ERROR, "; ".join(own) or drive.state.name
        elif not snapshot["booted"]:
            status.level, status.message = DiagnosticStatus.ERROR, snapshot["boot_error"] or "not booted"
        elif drive.state.name != "OPERATION_ENABLED":
            status.level, status.message = DiagnosticStatus.OK, f"{drive.state.name} (not enabled)"
        else:
            status.level, status.message = DiagnosticStatus.OK, "OPERATION_ENABLED"
        status.values = _values((
            ("state", drive.state.name), ("statusword", f"0x{drive.statusword:04X}"), ("nmt", drive.nmt_state),
            ("heartbeat_ok", alive), ("position_rad", f"{drive.position:.6f}"),
            ("torque_nm", f"{drive.torque:.3f}"), ("following_error_rad", f"{drive.following_error:.6f}"),
            ("last_emcy", drive.last_emcy_text or "none"), ("tpdos", drive.tpdo_count),
            ("mode_display", drive.mode_display), ("homed", snapshot["homed"][k])))
        statuses.append(status)
    return statuses


def bus_status(where: StatusNames, snapshot: dict, sync_period: float, last_trajectory: str,
               last_gripper_command: str) -> DiagnosticStatus:
    faults = snapshot["faults"]
    bus = DiagnosticStatus(name=f"{where.prefix}: bus", hardware_id=f"{where.prefix} {where.bus_id}")
    # What the bus does now: a trajectory that has ended no longer counts as streaming.
    activity = "idle"
    if snapshot["enabled"]:
        activity = "streaming" if snapshot["streaming"] else "holding"
    if faults:
        bus.level, bus.message = DiagnosticStatus.ERROR, "quick stop: " + "; ".join(faults)
    elif not snapshot["booted"]:
        bus.level, bus.message = DiagnosticStatus.ERROR, f"boot failed: {snapshot['boot_error']}"
    elif snapshot["bus_state"] != "ACTIVE":
        bus.level, bus.message = DiagnosticStatus.WARN, f"CAN bus {snapshot['bus_state']} ({snapshot['error_frames']} error frames)"
    elif snapshot["mode"] == Mode.QUICK_STOP:
        bus.level, bus.message = DiagnosticStatus.WARN, "halted (quick stop): call enable"
    elif activity == "idle":
        bus.level, bus.message = DiagnosticStatus.OK, "idle: drives disabled (call enable)"
    elif activity == "streaming":
        bus.level, bus.message = DiagnosticStatus.OK, "streaming a trajectory"
    else:
        bus.level, bus.message = DiagnosticStatus.OK, "holding position (enabled, no trajectory playing)"
    p99 = snapshot["late_p99"]
    gripper = snapshot["gripper"]
    bus.values = _values((
        ("activity", activity), ("sync_period_s", sync_period), ("ticks", snapshot["ticks"]),
        ("missed_periods", snapshot["missed"]), ("late_p99_ms", f"{p99 * 1e3:.3f}" if math.isfinite(p99) else "n/a"),
        ("unknown_frames", snapshot["unknown_frames"]), ("malformed_frames", snapshot["malformed_frames"]),
        ("send_failures", snapshot["send_failures"]), ("clamped_setpoints", snapshot["clamped"]),
        ("bus_state", snapshot["bus_state"]), ("error_frames", snapshot["error_frames"]),
        ("trajectories_accepted", snapshot["accepted"]), ("trajectories_rejected", snapshot["rejected"] + 0),
        ("trajectories_late", snapshot["late"]), ("last_trajectory", last_trajectory),
        ("gripper_output", "none" if gripper is None else
         "drive {joint} bit {bit}: {state}, {pending} switches pending, {applied} applied".format(
             state="on" if gripper["on"] else "off", **gripper)),
        ("last_gripper_command", last_gripper_command),
        ("last_event", snapshot["events"][-1][1] if snapshot["events"] else "")))
    return bus


def command_source_status(where: StatusNames, summary: dict, gripper: dict, intake_problem: str,
                          refused_recently: bool) -> DiagnosticStatus:
    """Who may move the robot and what was refused: the trajectory arbiter's summary with the gripper
    arbiter's counts; ERROR while the trajectory intake has stopped or a source is ambiguous, WARN for a
    while after a refusal (refused_recently)."""
    summary = dict(summary)
    summary["gripper_commands_from_sources"] = gripper["trajectories_from_sources"]
    summary["foreign_gripper_commands"] = gripper["foreign_trajectories"]
    summary["foreign_gripper_publishers"] = gripper["foreign_publishers"]
    if gripper["problem"] != "none" and summary["problem"] == "none":
        summary["problem"] = gripper["problem"]
    status = DiagnosticStatus(name=f"{where.prefix}: command source", hardware_id=f"{where.prefix} {where.bus_id}")
    if intake_problem:
        status.level, status.message = DiagnosticStatus.ERROR, intake_problem
    elif summary["problem"] != "none":
        status.level, status.message = DiagnosticStatus.ERROR, summary["problem"]
    elif refused_recently:
        status.level = DiagnosticStatus.WARN
        status.message = (f"refused {summary['foreign_trajectories']} trajectories from {summary['foreign_publishers']}, "
                          f"{summary['foreign_gripper_commands']} gripper commands from "
                          f"{summary['foreign_gripper_publishers']}")
    elif summary["recognised"] == "none":
        status.level, status.message = DiagnosticStatus.OK, f"waiting for {summary['sources']}"
    else:
        status.level, status.message = DiagnosticStatus.OK, f"executing trajectories of {summary['recognised']} only"
    status.values = [KeyValue(key=k, value=v) for k, v in summary.items()]
    return status
