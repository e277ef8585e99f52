"""Belts, parts on them and place targets: where a part is at any time. Pure numpy, no ROS.

A belt is a frame moving along a horizontal direction at a measured speed: a point on it that was at
p at time t0 is at p + v u (t - t0), u the unit travel direction. Its pick window is the stretch of
travel coordinates (distance along u from the belt's origin) inside which the robot may work on it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..codes import Code
from ..config import ConfigError
from ..goal_fields import POSITION_RANGE


@dataclass(frozen=True)
class MovingPose:
    """A tool pose (x, y, z, yaw) that moves with a constant horizontal velocity: pose at time t."""

    pose: np.ndarray       # (4,) at time `stamp`
    stamp: float
    velocity: np.ndarray   # (3,) m/s, horizontal (z = 0)

    def at(self, t: float | np.ndarray) -> np.ndarray:
        """Pose(s) at time(s) t: (4,) or (N, 4)."""
        t = np.asarray(t, dtype=float)
        dt = (t - self.stamp)[..., None]
        return self.pose + dt * np.append(self.velocity, 0.0)

    @classmethod
    def fixed(cls, pose) -> "MovingPose":
        return cls(np.asarray(pose, dtype=float), 0.0, np.zeros(3))


@dataclass(frozen=True)
class Belt:
    name: str
    origin: np.ndarray        # (3,) m, par4_base: a point of the belt's centre line at pick height
    direction: float          # rad from x: the travel direction
    speed: float              # m/s (>= 0)
    window: tuple             # (upstream, downstream) travel coordinates of the pick window, m
    width: float = 0.2        # m across the belt

    @property
    def unit(self) -> np.ndarray:
        return np.array([math.cos(self.direction), math.sin(self.direction), 0.0])

    @property
    def velocity(self) -> np.ndarray:
        return self.speed * self.unit

    def travel(self, xy) -> np.ndarray | float:
        """Travel coordinate(s) of horizontal position(s): m along the direction from the origin."""
        xy = np.asarray(xy, dtype=float)
        return (xy[..., :2] - self.origin[:2]) @ self.unit[:2]

    def lateral(self, xy) -> np.ndarray | float:
        xy = np.asarray(xy, dtype=float)
        normal = np.array([-self.unit[1], self.unit[0]])
        return (xy[..., :2] - self.origin[:2]) @ normal

    def time_to_travel(self, xy, coordinate: float) -> float:
        """s until a point at xy (now) reaches the travel coordinate (negative: it passed it)."""
        if self.speed <= 0:
            return math.inf if coordinate > self.travel(xy) else -math.inf
        return float((coordinate - self.travel(xy)) / self.speed)

    def carry(self, pose, stamp: float) -> MovingPose:
        """A pose on this belt seen at `stamp`, moving with it (at the belt's pick height)."""
        pose = np.array(pose, dtype=float)
        pose[2] = self.origin[2]
        return MovingPose(pose, float(stamp), self.velocity)

    def with_speed(self, speed: float) -> "Belt":
        return Belt(self.name, self.origin, self.direction, float(speed), self.window, self.width)


@dataclass(frozen=True)
class Part:
    """A detection: part `id` on `belt`, pose (x, y, z, yaw) in par4_base at time `stamp`."""

    id: str
    belt: str
    pose: np.ndarray
    stamp: float


@dataclass
class PlaceTargets:
    """Where parts go: fixed poses (cycled), a tray pattern, or the slots of a second belt (every
    `pitch` m, slot k at the belt's origin at time phase + k pitch / v).

    A tray's cells are filled once each, then again (the next tray); within one tray, each part goes
    to the free cell nearest to where its place arch effectively starts (`near`): a tray lies across
    the belt, so the order of its cells only moves the place arch's length, by up to the tray's width.
    Without `near` (or for poses, which may be a stacking order) they are taken in turn."""

    kind: str                          # "poses", "tray" or "belt"
    poses: list = field(default_factory=list)   # (4,) each: "poses", and the tray's cells
    belt: Belt | None = None
    pitch: float = 0.1
    phase: float = 0.0
    yaw: float = 0.0
    used: int = 0
    filled: set = field(default_factory=set)   # tray cells taken in the current tray

    def next_target(self, t_estimate: float, margin: float = 0.0, near=None) -> tuple[MovingPose, int]:
        """The place target of the next part, for an arrival near t_estimate: (moving pose, slot key).
        near: (x, y) the place arch heads from (a tray: the nearest free cell)."""
        if self.kind == "tray" and near is not None:
            free = [k for k in range(len(self.poses)) if k not in self.filled]
            xy = np.asarray(near, dtype=float)[:2]
            key = min(free, key=lambda k: float(np.hypot(*(np.asarray(self.poses[k])[:2] - xy))))
            return MovingPose.fixed(np.asarray(self.poses[key], dtype=float)), key
        if self.kind in ("poses", "tray"):
            key = self.used % len(self.poses)
            if self.kind == "tray":  # in turn: the first free cell
                key = min(k for k in range(len(self.poses)) if k not in self.filled)
            return MovingPose.fixed(np.asarray(self.poses[key], dtype=float)), key
        belt = self.belt
        lo, hi = belt.window
        # slot k's travel coordinate at time t: speed (t - phase) - k pitch; the most downstream free
        # slot that is still inside the window (minus margin) at the estimated arrival
        k = max(self.used, math.ceil((belt.speed * (t_estimate - self.phase) - (hi - margin)) / self.pitch))
        travel = belt.speed * (t_estimate - self.phase) - k * self.pitch
        if travel < lo:
            k = self.used
            travel = belt.speed * (t_estimate - self.phase) - k * self.pitch
        xy = belt.origin[:2] + travel * belt.unit[:2]
        pose = np.array([xy[0], xy[1], belt.origin[2], self.yaw])
        return MovingPose(pose, float(t_estimate), belt.velocity), k

    def commit(self, key: int) -> None:
        if self.kind == "tray":
            self.used += 1
            self.filled.add(key)
            if len(self.filled) >= len(self.poses):  # the tray is full: the next one starts empty
                self.filled.clear()
        elif self.kind == "poses":
            self.used += 1
        else:
            self.used = key + 1


def _setting(name: str, value, low: float, high: float) -> float:
    """value as a finite float within [low, high], else ConfigError naming the setting."""
    try:
        number = float(value)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{name}: expected a number, got {value!r}") from error
    if not (math.isfinite(number) and low <= number <= high):
        raise ConfigError(f"{name}: expected a finite number in [{low:g}, {high:g}], got {number:g}")
    return number


def _coordinates(name: str, value, count: int) -> np.ndarray:
    """count finite coordinates (m) within goal_fields.POSITION_RANGE, else ConfigError naming the setting
    (a tray's cells are origin + index * pitch: 1e308 overflowed to infinite cells)."""
    try:
        array = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{name}: expected {count} numbers, got {value!r}") from error
    low, high = POSITION_RANGE
    if array.shape != (count,) or not np.all(np.isfinite(array)) or np.any(array < low) or np.any(array > high):
        raise ConfigError(f"{name}: expected {count} finite numbers within [{low:g}, {high:g}] m, got {value!r}")
    return array


@dataclass(frozen=True)
class GripperTiming:
    activation: float = 0.035   # s from the grip command to the part held (vacuum built up)
    release: float = 0.035      # s from the release command to the part free


@dataclass
class ConveyorConfig:
    belts: dict
    pick_belt: str
    place: PlaceTargets
    gripper: GripperTiming
    lift_height: float
    clearance_height: float
    part_height: float          # m above the belt surface where the tool meets a part
    lookahead: float            # s of planned motion kept ahead of now

    @classmethod
    def from_parameters(cls, params: dict) -> "ConveyorConfig":
        """The `conveyor` section of the parameters (config/conveyor.yaml); ConfigError names the key."""
        conveyor = dict(params.get("conveyor", params))
        names = list(conveyor.get("belts", []))
        if not names:
            raise ConfigError("conveyor.belts: at least one belt name")
        belts = {}
        for name in names:
            section = dict(conveyor.get(name, {}))
            try:
                origin = _coordinates(f"conveyor.{name}.origin", section["origin"], 3)
                window = tuple(float(v) for v in section["window"])
                direction = _setting(f"conveyor.{name}.direction", section["direction"], -2 * math.pi, 2 * math.pi)
                belt = Belt(name, origin, direction, float(section["speed"]), window,
                            _setting(f"conveyor.{name}.width", section.get("width", 0.2), 0.0, 2.0))
            except ConfigError:
                raise
            except (KeyError, TypeError, ValueError) as error:
                raise ConfigError(f"conveyor.{name}: needs origin [x, y, z], direction, speed, window "
                                  f"[upstream, downstream] ({error})") from error
            if not (math.isfinite(belt.speed) and 0 <= belt.speed <= 5.0):
                raise ConfigError(f"conveyor.{name}.speed: expected 0..5 m/s, got {belt.speed}")
            if len(window) != 2 or not window[0] < window[1]:
                raise ConfigError(f"conveyor.{name}.window: expected [upstream, downstream] with upstream "
                                  f"< downstream, got {section['window']}")
            belts[name] = belt
        pick_belt = str(conveyor.get("pick_belt", names[0]))
        if pick_belt not in belts:
            raise ConfigError(f"conveyor.pick_belt: '{pick_belt}' is not one of the belts {names}")
        place = dict(conveyor.get("place", {}))
        kind = str(place.get("kind", "tray"))
        yaw = _setting("conveyor.place.yaw", place.get("yaw", 0.0), -2 * math.pi, 2 * math.pi)
        if kind == "tray":
            origin = _coordinates("conveyor.place.origin", place.get("origin", [0.0, 0.1525, -0.875]), 3)
            rows, columns = int(place.get("rows", 1)), int(place.get("columns", 1))
            pitch = _coordinates("conveyor.place.pitch", place.get("pitch", [0.05, 0.05]), 2)
            if not (1 <= rows <= 1000 and 1 <= columns <= 1000):
                raise ConfigError("conveyor.place: a tray needs rows and columns in [1, 1000]")
            cells = [np.array([origin[0] + c * pitch[0], origin[1] + r * pitch[1], origin[2], yaw])
                     for r in range(rows) for c in range(columns)]
            targets = PlaceTargets("tray", cells, yaw=yaw)
        elif kind == "poses":
            flat = np.array(place.get("poses", []), dtype=float).reshape(-1)
            if not flat.size or flat.size % 4 or not np.all(np.isfinite(flat)):
                raise ConfigError("conveyor.place.poses: a flat list of x, y, z, yaw quadruples")
            poses = list(flat.reshape(-1, 4))
            targets = PlaceTargets("poses", poses, yaw=yaw)
        elif kind == "belt":
            name = str(place.get("belt", ""))
            if name not in belts or name == pick_belt:
                raise ConfigError(f"conveyor.place.belt: '{name}' must be a belt other than the pick belt")
            pitch = _setting("conveyor.place.pitch", place.get("pitch", 0.1), 1e-3, 10.0)
            targets = PlaceTargets("belt", belt=belts[name], pitch=pitch, yaw=yaw)
        else:
            raise ConfigError(f"conveyor.place.kind: 'tray', 'poses' or 'belt', got '{kind}'")
        gripper = dict(conveyor.get("gripper", {}))
        timing = GripperTiming(float(gripper.get("activation_time", 0.035)), float(gripper.get("release_time", 0.035)))
        if not (0 <= timing.activation <= 2 and 0 <= timing.release <= 2):
            raise ConfigError("conveyor.gripper: activation_time and release_time in [0, 2] s")
        lift, clearance = float(conveyor.get("lift_height", 0.025)), float(conveyor.get("clearance_height", 0.005))
        if not 0 < clearance <= lift <= 0.2:
            raise ConfigError(f"conveyor: need 0 < clearance_height ({clearance}) <= lift_height ({lift}) <= 0.2")
        return cls(belts, pick_belt, targets, timing, lift, clearance,
                   _setting("conveyor.part_height", conveyor.get("part_height", 0.0), -0.5, 0.5),
                   _setting("conveyor.lookahead", conveyor.get("lookahead", 0.25), 0.05, 10.0))


def reason_for(code: Code) -> str:
    return {Code.UNREACHABLE: "out of reach", Code.OUT_OF_ROTATION_RANGE: "yaw out of range",
            Code.SINGULAR: "near a singularity", Code.JOINT_LIMITS: "joint limits",
            Code.TORQUE_LIMITS: "torque limits"}.get(code, code.name.lower())
