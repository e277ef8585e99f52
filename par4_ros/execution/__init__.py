"""Goal execution of the trajectory node, without ROS (see runner.py for the shape of it).

- settings: `Settings` (model, kinematics, dynamics, checker, limits, timing, tolerances) from parameters;
- timeline: `Piece`, `Timeline` (commanded joints at any time), `DelayEstimator` (bridge playback delay);
- feedback: `RobotFeedback` (joint states, drive states, following errors), `SilenceWatch`, `RefusalWatch`
  (the bridge's refusals of the pieces sent), `sec_nanosec` (a piece's stamp);
- runner: `Execution` (run_cycles, move_to, monitor, jerk-limited stop), `GoalFailure`, outcomes;
- cycles: measured cycle times and per-cycle metrics.
"""
from .cycles import CycleMetricsData, crossing, cycle_metrics, cycle_times
from .feedback import RefusalWatch, RobotFeedback, SilenceWatch, StateBuffer, sec_nanosec
from .runner import (CyclesFeedback, CyclesOutcome, Event, Execution, GoalFailure, MoveFeedback, MoveOutcome,
                     Outputs, Record, Tolerances, finite_nonnegative)
from .settings import Settings, default_parameters
from .timeline import CycleWindow, DelayEstimator, Piece, RepeatedPlan, Tail, Timeline, repeat_piece

__all__ = [
    "CycleMetricsData", "CycleWindow", "CyclesFeedback", "CyclesOutcome", "DelayEstimator", "Event",
    "Execution", "GoalFailure", "MoveFeedback", "MoveOutcome", "Outputs", "Piece", "Record", "RefusalWatch",
    "RepeatedPlan", "RobotFeedback", "Settings", "SilenceWatch", "StateBuffer", "Tail", "Timeline", "Tolerances", "crossing",
    "cycle_metrics", "cycle_times", "default_parameters", "finite_nonnegative", "repeat_piece", "sec_nanosec",
]
