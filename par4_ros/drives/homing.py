"""Where the arms are: CiA 402 homing (mode 6) for incremental encoders, and calibration of the zero
offsets for absolute encoders.

Homing: a joint with a homing method in config (drives.homing_method, 0x6098) is homed by its drive:
method, speeds (0x6099:01 search for switch, :02 search for zero), acceleration (0x609A) and home
offset (0x607C) are written at boot; `home()` switches those drives to mode 6 (confirmed in 0x6061),
enables them, starts homing with the rising edge of controlword bit 4, waits for statusword bit 12
(homing attained) with bit 10 (target reached), or fails on bit 13 (homing error) or after
homing_timeout; then disables them and switches back to CSP (mode 8, confirmed).

Calibration: with the arms held at a known reference pose (drives.calibration_pose), `calibrate()`
computes each joint's zero offset (counts at q = 0) from the position it reads, and writes them to
calibration_file, a ROS params file the next start reads (drives.zero_offset).

Units: positions in encoder increments, velocities in increments/s, accelerations in increments/s^2
(the factor group 0x608F-0x6097 at its identity setting; see README, can_bridge).
"""
from __future__ import annotations

import os
import time
from typing import Optional, Sequence

import numpy as np
import yaml

from . import cia402
from .cia402 import State
from .status import BootError, Mode
from .units import JointScaling


def zero_offsets(counts: Sequence[int], scaling: JointScaling, pose: Sequence[float]) -> list[int]:
    """Counts at q = 0 for each joint, given the counts read with the arms at `pose` (rad)."""
    counts = np.asarray(counts, dtype=float)
    pose = np.asarray(pose, dtype=float)
    return [int(v) for v in np.rint(counts - scaling.direction * pose * scaling.counts_per_radian)]


def write_calibration(path: str, offsets: Sequence[int], pose: Sequence[float]) -> None:
    """A ROS params file with drives.zero_offset (written atomically)."""
    document = {"/**": {"ros__parameters": {"drives": {"zero_offset": [int(v) for v in offsets]}}}}
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    temporary = f"{path}.tmp"
    with open(temporary, "w") as stream:
        stream.write(f"# par4_ros can_bridge calibration: zero offsets (counts at q = 0), measured with the arms\n"
                     f"# at calibration_pose {list(map(float, pose))} rad on {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        yaml.safe_dump(document, stream, default_flow_style=None)
    os.replace(temporary, path)


def read_calibration(path: str, n: int = 4) -> Optional[list[int]]:
    """drives.zero_offset of a calibration file; None if there is no file; ValueError if it is bad."""
    if not path or not os.path.exists(path):
        return None
    with open(path) as stream:
        document = yaml.safe_load(stream) or {}
    try:
        offsets = next(iter(document.values()))["ros__parameters"]["drives"]["zero_offset"]
    except (KeyError, TypeError, StopIteration, AttributeError):
        raise ValueError(f"{path}: no ros__parameters.drives.zero_offset") from None
    if not isinstance(offsets, list) or len(offsets) != n or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in offsets):
        raise ValueError(f"{path}: drives.zero_offset must be {n} integers, got {offsets!r}")
    return offsets


class HomingMixin:
    """DriveMaster's homing and calibration."""

    _homing_joints: frozenset = frozenset()
    _homing_started: dict = {}

    def _configure_homing(self, k: int, write) -> None:
        setup, scaling = self.setups[k], self.scaling
        counts_per_rad = float(scaling.counts_per_radian[k])
        modes = self.drives[k].supported_modes
        if modes is not None and not modes & cia402.SUPPORTED_HOMING:
            raise BootError(f"homing_method {setup.homing_method} configured but the drive has no homing "
                               f"mode (0x6502 = 0x{modes:08X}, bit 5 = 0)")
        write(cia402.HOMING_METHOD, 0, "<b", setup.homing_method)
        write(cia402.HOMING_SPEEDS, 1, "<I", round(setup.homing_speed_switch * counts_per_rad))
        write(cia402.HOMING_SPEEDS, 2, "<I", round(setup.homing_speed_zero * counts_per_rad))
        write(cia402.HOMING_ACCELERATION, 0, "<I", round(setup.homing_acceleration * counts_per_rad))
        offset = round(float(scaling.direction[k]) * setup.home_offset * counts_per_rad)
        write(cia402.HOME_OFFSET, 0, "<i", int(offset))

    def unhomed_joints(self) -> list[str]:
        """Joints whose zero is not known: not homed (homing method), not calibrated (absolute)."""
        return [self.joint_names[k] for k, setup in enumerate(self.setups)
                if not (self.homed[k] if setup.homing_method else self.calibrated)]

    def _switch_mode(self, joints, mode: int) -> None:
        for k in joints:
            self._sdo[self.drives[k].node_id].download(cia402.MODES_OF_OPERATION, 0, "<b", mode)
            self._confirm_mode(self.drives[k], mode)

    def home(self) -> tuple[bool, str]:
        """Home the joints that have a homing method (see the module docstring)."""
        joints = [k for k, setup in enumerate(self.setups) if setup.homing_method]
        if not joints:
            return False, "no joint has a homing method (drives.homing_method); absolute encoders: calibrate"
        with self.lock:
            if not self.booted:
                return False, f"drives not booted: {self.boot_error or 'boot pending'}"
            if self.faults:
                return False, "fault latched (" + "; ".join(self.faults) + "): call reset_fault first"
            if self.mode != Mode.DISABLED:
                return False, f"drives must be disabled to home (mode {self.mode.value}): call disable"
        names = ", ".join(self.joint_names[k] for k in joints)
        try:
            self._switch_mode(joints, cia402.MODE_HOMING)
        except Exception as error:
            return False, f"homing {names}: {error}"
        with self.lock:
            self._homing_joints, self._homing_started = frozenset(joints), {}
            for k in joints:
                self.homed[k] = False
            self.mode = Mode.HOMING
            self._event(f"homing {names}")
        ok, message = self._run_homing(joints)
        with self.lock:
            if self.mode == Mode.HOMING:
                self.mode = Mode.DISABLED
            self._homing_joints = frozenset()
        # Power stages off, then back to CSP.
        deadline = self.clock() + 1.0
        while self.clock() < deadline and any(self.drives[k].state == State.OPERATION_ENABLED for k in joints):
            time.sleep(0.005)
        try:
            self._switch_mode(joints, self.operating_mode)
        except Exception as error:  # SdoError, BootError: said in the answer
            return False, f"homing {names}: {message}; switching back to CSP failed: {error}"
        if ok:
            with self.lock:
                for k in joints:
                    self.homed[k] = True
                self._event(f"homed {names}")
        return ok, message

    def _run_homing(self, joints) -> tuple[bool, str]:
        drives = [self.drives[k] for k in joints]
        deadline = self.clock() + self.config.enable_timeout
        while not all(d.state == State.OPERATION_ENABLED for d in drives):
            if self.mode != Mode.HOMING:
                return False, "homing interrupted: " + ("; ".join(self.faults) or self.mode.value)
            if self.clock() > deadline:
                states = ", ".join(f"{d.node_id}: {d.state.name}" for d in drives)
                return False, f"homing: drives not enabled within {self.config.enable_timeout} s ({states})"
            time.sleep(0.002)
        with self.lock:
            start_tick = self._tick
            self._homing_started = {k: True for k in joints}
        deadline = self.clock() + self.config.homing_timeout
        while True:
            with self.lock:
                if self.mode != Mode.HOMING:
                    return False, "homing interrupted: " + ("; ".join(self.faults) or self.mode.value)
                fresh = [d for d in drives if d.tpdo_tick > start_tick + 2]
                failed = [d for d in fresh if d.statusword & cia402.SW_HOMING_ERROR]
                done = [d for d in fresh if d.statusword & cia402.SW_HOMING_ATTAINED
                        and d.statusword & cia402.SW_TARGET_REACHED]
            if failed:
                return False, "homing error (statusword bit 13) on drive(s) " + ", ".join(
                    f"{d.node_id} ({d.joint_name})" for d in failed)
            if len(done) == len(drives):
                return True, "homed: " + ", ".join(f"{d.joint_name} at {d.position:.4f} rad" for d in drives)
            if self.clock() > deadline:
                waiting = [f"{d.node_id} ({d.joint_name})" for d in drives if d not in done]
                return False, f"homing timed out after {self.config.homing_timeout} s: drive(s) {', '.join(waiting)}"
            time.sleep(0.005)

    def calibrate(self) -> tuple[bool, str]:
        """Absolute encoders: zero offsets from the arms at drives.calibration_pose, to calibration_file."""
        path = self.config.calibration_file
        if not path:
            return False, "calibration_file is not set"
        with self.lock:
            if not self.booted:
                return False, f"drives not booted: {self.boot_error or 'boot pending'}"
            if self.mode != Mode.DISABLED:
                return False, "drives must be disabled (arms held at the reference pose) to calibrate"
            counts = [d.position_counts for d in self.drives]
            stale = [d.node_id for d in self.drives if d.tpdo_tick < self._tick - self.config.tpdo_stale_periods]
        if stale or any(c is None for c in counts):
            return False, f"no fresh position from drive(s) {stale}"
        pose = self.calibration_pose
        offsets = zero_offsets(counts, self.scaling, pose)
        try:
            write_calibration(path, offsets, pose)
        except OSError as error:
            return False, f"cannot write {path}: {error}"
        self._event(f"calibrated: zero offsets {offsets} written to {path}")
        return True, f"zero offsets {offsets} written to {path}; they take effect at the next start"

    calibration_pose: Sequence[float] = (0.0, 0.0, 0.0, 0.0)

