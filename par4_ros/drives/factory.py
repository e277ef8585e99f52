"""Build the bridge's pieces from configuration: BridgeConfig, JointScaling, motor models, feed-forward.

The simulated drives' arm model and the bridge's feed-forward come from the same numbers: the dynamics
core's actuator inertia (par4_ros.dynamics, config/par4.yaml `dynamics`) plus a quarter of the moving
plate's mass at the elbow radius, its arm gravity moment and its torque limits.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from ..config import ConfigError, config_path
from ..model import Par4Model
from .drive_setup import drive_setups
from .gripper import GripperOutputConfig
from .homing import read_calibration
from .master import ActuatorTorqueModel, BridgeConfig, DriveMaster, load_can_parameters
from .sim_drive import MotorModel
from .sim_drive_set import SimulatedDriveSet
from .units import JointScaling

FALLBACK_INERTIA = 0.08        # kg m^2: used only if the dynamics core cannot be loaded
FALLBACK_TORQUE_LIMIT = 70.0   # N.m
FALLBACK_GRAVITY = 1.16        # N.m


def dynamics_defaults(par4_params: Optional[Mapping[str, Any]] = None) -> tuple[np.ndarray, np.ndarray, float, str]:
    """(inertia (4,), torque limits (4,), gravity amplitude, source) from the dynamics core."""
    try:
        from ..dynamics import Par4Dynamics
        dynamics = Par4Dynamics.from_parameters(par4_params) if par4_params is not None else Par4Dynamics.load()
        p = dynamics.params
        arm_length = dynamics.model.geometry.arm_length if hasattr(dynamics, "model") else 0.375
        moving = p.half_1_total_mass + p.half_2_total_mass + p.payload_mass
        inertia = np.asarray(dynamics.actuator_inertia, dtype=float) + moving / 4 * arm_length ** 2
        limits = np.asarray(dynamics.torque_limits, dtype=float)
        gravity = float(dynamics.gravity_moment * p.gravity)
        return inertia, limits, gravity, "par4_ros.dynamics"
    except Exception as error:  # the dynamics core is optional for the bridge; say what was used
        return (np.full(4, FALLBACK_INERTIA), np.full(4, FALLBACK_TORQUE_LIMIT), FALLBACK_GRAVITY,
                f"fallback defaults ({error!r})")


def motor_models(sim: Mapping[str, Any], par4_params=None) -> tuple[list[MotorModel], str]:
    inertia, limits, gravity, source = dynamics_defaults(par4_params)

    def vector(key, fallback):
        values = sim.get(key, [0.0] * 4)
        if not isinstance(values, (list, tuple)) or len(values) != 4:
            raise ConfigError(f"sim.{key}: expected 4 numbers, got {values!r}")
        out = []
        for k, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"sim.{key}[{k}]: expected a finite number, got {v!r}")
            out.append(float(v) if v > 0 else float(fallback[k]))
        return out

    def number(key, default, minimum=0.0):
        value = sim.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < minimum:
            raise ConfigError(f"sim.{key}: expected a finite number >= {minimum}, got {value!r}")
        return float(value)

    inertias, torque_limits = vector("inertia", inertia), vector("torque_limit", limits)
    g = sim.get("gravity_torque", -1.0)
    if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g):
        raise ConfigError(f"sim.gravity_torque: expected a number, got {g!r}")
    gravity_torque = float(g) if g >= 0 else gravity
    bandwidth = number("bandwidth", 40.0, 1e-3)
    damping = number("damping", 0.9, 1e-3)
    friction = number("viscous_friction", 0.2)
    models = [MotorModel(inertia=inertias[k], torque_limit=torque_limits[k], gravity_torque=gravity_torque,
                         viscous_friction=friction, bandwidth_hz=bandwidth, damping=damping) for k in range(4)]
    return models, source


def joint_angles(section: Mapping[str, Any], key: str, default: float, model: Par4Model, where: str) -> list[float]:
    """Four joint angles (rad) within the joint limits from section[key]; ConfigError otherwise."""
    values = section.get(key, [default] * 4)
    if not isinstance(values, (list, tuple)) or len(values) != 4 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and model.limits.position_min <= v <= model.limits.position_max
            for v in values):
        raise ConfigError(f"{where}.{key}: expected 4 angles within the joint limits, got {values!r}")
    return [float(v) for v in values]


def initial_positions(sim: Mapping[str, Any], model: Par4Model) -> list[float]:
    return joint_angles(sim, "initial_position", 0.6, model, "sim")


def calibration_pose(drives: Mapping[str, Any], model: Par4Model) -> list[float]:
    """drives.calibration_pose: the joint angles (rad) of the reference pose `calibrate` assumes."""
    return joint_angles(drives, "calibration_pose", 0.0, model, "drives")


def feedforward_model(config: BridgeConfig, motors: Sequence[MotorModel]):
    """Per-tick feed-forward (also the fallback of 'full' while holding)."""
    if config.feedforward == "none":
        return None
    return ActuatorTorqueModel([m.inertia for m in motors], motors[0].gravity_torque, motors[0].viscous_friction)


class DynamicsTorqueModel:
    """feedforward 'full': the Par4's inverse dynamics (par4_ros.dynamics, paper eqs. 17-35) at every
    trajectory point. Joint states -> tool pose by FK, tool velocity through the Jacobians, tool
    acceleration likewise; rows the model cannot evaluate (FK failure,
    singular pose) fall back to the decoupled actuator model."""
    # Tool acceleration: the kinematics' tool_accelerations (exact), else differentiated along the points.

    def __init__(self, model: Par4Model, par4_params, fallback: ActuatorTorqueModel):
        from ..dynamics import Par4Dynamics
        from ..kinematics import Par4Kinematics
        self.kinematics = Par4Kinematics(model)
        self.dynamics = (Par4Dynamics.from_parameters(par4_params) if par4_params is not None
                         else Par4Dynamics.load())
        self.fallback = fallback
        # The first FK call sets up the kinematics' initial guesses (tens of ms): not on a trajectory's time.
        q = np.full((1, 4), 0.6)
        self(np.zeros(1), q, np.zeros_like(q), np.zeros_like(q))

    def __call__(self, times, q, qd, qdd) -> np.ndarray:
        torques = self.fallback(q, qd, qdd)
        fk = self.kinematics.forward(q)
        X = np.asarray(fk.X, dtype=float)
        Xd = np.asarray(self.kinematics.tool_velocities(q, X, qd), dtype=float)
        if hasattr(self.kinematics, "tool_accelerations"):
            Xdd = np.asarray(self.kinematics.tool_accelerations(q, X, qd, qdd), dtype=float)
        else:
            Xdd = np.gradient(Xd, times, axis=0) if len(times) > 1 else np.zeros_like(Xd)
        breakdown = self.dynamics.torques(X, Xd, Xdd)
        valid = np.asarray(breakdown.valid, dtype=bool) & np.all(np.isfinite(breakdown.total), axis=1)
        torques[valid] = breakdown.total[valid]
        return torques


def build(params: Mapping[str, Any], model: Par4Model, par4_params=None, simulate: Optional[bool] = None,
          sim_node_ids: Optional[Sequence[int]] = None):
    """(DriveMaster, SimulatedDriveSet or None, note) from the nested can.yaml parameters.

    Nothing is started: call sims.start() (if any), then master.open() and master.boot()."""
    config = BridgeConfig.from_parameters(params)
    drives = dict(params.get("drives", {}))
    try:
        offsets = read_calibration(config.calibration_file, len(config.node_ids))
    except (ValueError, OSError, yaml.YAMLError) as error:
        raise ConfigError(f"calibration_file: {error}") from None
    if offsets is not None:
        drives["zero_offset"] = offsets  # measured by `calibrate`: over the config's
    scaling = JointScaling.from_parameters(drives)
    motors, source = motor_models(params.get("sim", {}), par4_params)
    simulate = config.simulate if simulate is None else simulate
    sims = None
    if simulate:
        lockstep = params.get("sim", {}).get("lockstep", False)
        if not isinstance(lockstep, bool):
            raise ConfigError(f"sim.lockstep: expected true or false, got {lockstep!r}")
        # Lock-step drives answer inline (in step with the master); on the wall clock they stand in
        # for hardware, with a thread of their own that the master's SYNC never waits for.
        sims = SimulatedDriveSet.from_parameters(
            {"node_ids": list(config.node_ids), "channel": config.channel}, scaling, motors,
            node_ids=sim_node_ids, initial_positions=initial_positions(params.get("sim", {}), model),
            inline=lockstep)
        for drive in sims.drives.values():
            drive.lockstep = lockstep
            # Off lock-step the simulated drives extrapolate as configured (a real drive: its manual).
            drive.extrapolation_time = 0.0 if lockstep else config.extrapolation_time
    setups = drive_setups(drives, config.node_ids, base_dir=str(config_path("")))
    _, torque_limits, _, _ = dynamics_defaults(par4_params)
    gripper = GripperOutputConfig.from_parameters(params.get("gripper_output"))
    master = DriveMaster(config, scaling, model, torque_model=feedforward_model(config, motors), setups=setups,
                         torque_limits=[m.torque_limit for m in motors] if simulate else torque_limits,
                         gripper=gripper)
    if sims is not None and lockstep:
        master.extrapolation_periods = 0  # lock-step drives pause with this process: the stream pauses too
        master.buffer_lead_periods = 0    # ... and take one record per SYNC: none ahead (buffered_stream.py)
    master.calibration_pose = calibration_pose(drives, model)
    master.calibrated = offsets is not None
    if config.feedforward == "full":
        master.trajectory_torque_model = DynamicsTorqueModel(model, par4_params, master.torque_model)
    return master, sims, f"drive model from {source}"


def default_parameters() -> dict[str, Any]:
    return load_can_parameters()
