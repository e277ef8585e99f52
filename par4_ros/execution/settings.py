"""Everything a plan and its execution depend on, built as a whole from the trajectory parameters."""
from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import ConfigError, config_path, load_parameters
from ..dynamics import DynamicParameters, Par4Dynamics
from ..goal_fields import POSITION_RANGE
from ..kinematics import Par4Kinematics
from ..model import Par4Model
from ..motion_check import MotionChecker
from ..trajectory import PlanningError, ToolLimits


@dataclass(frozen=True)
class Settings:
    model: Par4Model
    kinematics: Par4Kinematics
    dynamics: Par4Dynamics
    checker: MotionChecker
    limits: ToolLimits
    approach: ToolLimits
    torque_scaling: bool
    cycle: dict
    timing: dict
    tolerances: dict

    @classmethod
    def from_parameters(cls, params: dict) -> "Settings":
        """ConfigError (one line) for any inconsistent value; the caller keeps its last good settings."""
        model = Par4Model.from_parameters(params)
        kinematics = Par4Kinematics(model)
        dynamics = Par4Dynamics(model, DynamicParameters.from_parameters(params), kinematics)
        motion = dict(params.get("motion", {}))
        timing = {k: float(v) for k, v in dict(params.get("timing", {})).items()}
        limits = ToolLimits(**{k: motion[k] for k in ("max_speed", "max_acceleration", "max_jerk",
                                                      "max_yaw_rate", "max_yaw_acceleration",
                                                      "max_yaw_jerk")},
                            per_axis=bool(motion.get("per_axis", False)))
        approach_params = dict(params.get("approach", {}))
        approach = ToolLimits(approach_params["max_speed"], approach_params["max_acceleration"],
                              approach_params["max_jerk"], limits.max_yaw_rate / 4,
                              limits.max_yaw_acceleration / 16, limits.max_yaw_jerk / 64)
        try:
            limits.validate()
            approach.validate()
        except PlanningError as error:
            raise ConfigError(error.message) from error
        cycle = dict(params.get("cycle", {}))
        center = cycle.get("center")
        low, high = POSITION_RANGE  # as a goal's centre: 1e308 was taken (ros2 param set) and planned with
        if not isinstance(center, (list, tuple)) or len(center) != 3 or not all(
                isinstance(v, (int, float)) and math.isfinite(v) and low <= v <= high for v in center):
            raise ConfigError(f"cycle.center: expected 3 finite numbers within [{low:g}, {high:g}] m, got {center!r}")
        if not 0 < cycle["clearance_height"] <= cycle["lift_height"]:
            raise ConfigError(f"cycle.clearance_height ({cycle['clearance_height']}) must be in "
                              f"(0, lift_height = {cycle['lift_height']}]")
        if timing["check_period"] > timing["sample_period"]:
            raise ConfigError("timing.check_period must not exceed timing.sample_period")
        checker = MotionChecker(dynamics, timing["check_period"], float(motion.get("max_time_scaling", 4.0)))
        tolerances = {k: float(v) for k, v in dict(params.get("tolerances", {})).items()}
        return cls(model, kinematics, dynamics, checker, limits, approach,
                   bool(motion.get("torque_scaling", True)), cycle, timing, tolerances)

    @classmethod
    def load(cls) -> "Settings":
        """The configured settings (par4.yaml + trajectory.yaml), as the node starts with them."""
        return cls.from_parameters(default_parameters())


def default_parameters() -> dict:
    """par4.yaml (robot) merged with trajectory.yaml (the trajectory node); a source tree's config is
    the fallback for trajectory.yaml when an older install tree lacks it."""
    params = load_parameters(name="par4.yaml")
    path = config_path("trajectory.yaml")
    if not path.exists():
        from .. import config as config_module

        path = config_module._SOURCE_CONFIG / "trajectory.yaml"  # noqa: SLF001
    own = load_parameters(path)
    for key, value in own.items():
        params[key] = value
    return params
