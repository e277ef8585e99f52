"""The bridge's parameters (can.yaml, the node's ROS parameters): BridgeConfig, checked field by field
(types as rcl gives them, ranges, the combinations that cannot work) before any bus is opened, and
load_can_parameters. DriveMaster (master.py) and the node read them from here."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from ..config import ConfigError, _SOURCE_CONFIG, config_path, load_parameters, typed_value
from . import ip_buffer, loopback
from .boot import _interpolation_period_code
from .buffered_stream import BUFFER_MARGIN
from .kernel_sync import check_sync_source

FEEDFORWARD_MODES = ("none", "actuator", "full")
DRIVE_MODES = ("csp", "ip_buffered")
INTERFACES = ("virtual", "socketcan", "pcan", "kvaser", "slcan", "ixxat", "vector", "socketcand", "gs_usb",
              loopback.INTERFACE)
OPTIONAL_STRINGS = ("trace_file", "calibration_file")  # "" = not used


@dataclass(frozen=True)
class BridgeConfig:
    interface: str = "virtual"
    channel: str = "par4_can"
    bitrate: int = 1_000_000
    simulate: bool = True
    node_ids: tuple[int, ...] = (1, 2, 3, 4)
    sync_period: float = 0.002
    busy_wait: float = 0.0002
    boot_timeout: float = 2.0
    sdo_timeout: float = 0.2
    heartbeat_period: float = 0.05
    heartbeat_timeout: float = 0.15
    tpdo_stale_periods: int = 10
    following_error_limit: float = 0.05
    max_step_per_period: float = 0.07
    start_tolerance: float = 0.02
    enable_timeout: float = 1.0
    feedforward: str = "actuator"
    quick_stop_deceleration: float = 500.0
    realtime_priority: int = 0  # SCHED_FIFO priority of the SYNC thread (0 = normal scheduling)
    # The CPU every thread of the bus process runs on (-1: any). On a VM each virtual CPU is stalled by the
    # host on its own, and an interpreter spread over two CPUs (SYNC on one, the receive thread holding the
    # interpreter lock on the other) is stalled by both; on the robot PC, a core kept free (isolcpus).
    realtime_cpu: int = -1
    following_error_periods: int = 2  # TPDO samples in a row the following error must persist (0x6066)
    # The bus (see README, can_bridge: "A real bus").
    nmt_broadcast: bool = False       # NMT to node 0 (every device on the bus) instead of each drive
    master_node_id: int = 127         # the bridge's node id: its heartbeat is 0x700 + this
    master_heartbeat_period: float = 0.02  # s, the bridge's heartbeat (0 = none)
    master_heartbeat_timeout: float = 0.1  # s, the drives' consumer time for it (0x1016)
    rpdo_timeout: float = 0.1         # s, RPDO deadline monitoring on the drives (0x1400:05; 0 = off)
    abort_connection_option: int = 3  # 0x6007: what a drive does when the master is lost (1 fault, 2 disable, 3 quick stop)
    quick_stop_option: int = 2        # 0x605A (2: stop on the quick stop ramp, then switch on disabled)
    drive_limits: bool = True         # write 0x607D, 0x6080, 0x6072 from our limits
    drive_limit_margin: float = 0.02  # rad added to the joint limits for 0x607D
    mode_switch_timeout: float = 0.5  # s for 0x6061 to show a mode written to 0x6060
    require_homing: bool = False      # refuse trajectories until every joint is homed or calibrated
    homing_timeout: float = 30.0      # s per homing run
    calibration_file: str = ""        # params file the `calibrate` service writes (zero offsets)
    trace_file: str = ""              # CAN trace of the whole bus: .log (candump), .asc or .blf; "" = none
    # s the drives bridge missed SYNC periods by continuing the last targets' motion (CSP extrapolation):
    # the stream then follows the bus clock through up to that many missed periods; 0 = the drives hold,
    # the stream pauses (and with lock-step simulated drives it always pauses: factory.build).
    extrapolation_time: float = 0.0
    # What the drives run: csp (cyclic synchronous position, one target per SYNC) or ip_buffered
    # (interpolated position mode 7 with its input buffer 0x60C4: records sent ip_buffer_lead ahead, so
    # a missed SYNC period costs nothing while the buffer holds records; buffered_stream.py).
    drive_mode: str = "csp"
    ip_buffer_lead: float = 0.02  # s the records go ahead of the drives (ip_buffered)
    # Who sends SYNC: master (the SYNC thread, stamped as it sends) or kernel (a periodic task,
    # SocketCAN's broadcast manager; the master takes each SYNC's time from the frame it receives back
    # and refills the buffers after it: kernel_sync.py).
    sync_source: str = "master"

    # (lo, hi) ranges, also used for the ROS parameter descriptors.
    RANGES = {
        "bitrate": (10_000, 1_000_000), "sync_period": (0.0005, 0.02), "busy_wait": (0.0, 0.002),
        "boot_timeout": (0.05, 30.0), "sdo_timeout": (0.01, 5.0), "heartbeat_period": (0.005, 1.0),
        "heartbeat_timeout": (0.01, 5.0), "tpdo_stale_periods": (1, 100), "following_error_limit": (0.001, 0.5),
        "max_step_per_period": (0.0001, 0.2), "start_tolerance": (0.0, 0.2), "enable_timeout": (0.05, 10.0),
        "quick_stop_deceleration": (10.0, 100000.0), "realtime_priority": (0, 99), "realtime_cpu": (-1, 1023), "following_error_periods": (1, 100),
        "master_node_id": (1, 127), "master_heartbeat_period": (0.0, 1.0), "master_heartbeat_timeout": (0.002, 10.0),
        "rpdo_timeout": (0.0, 10.0), "abort_connection_option": (0, 3), "quick_stop_option": (0, 8),
        "drive_limit_margin": (0.0, 0.5), "mode_switch_timeout": (0.01, 10.0), "homing_timeout": (0.1, 600.0),
        "extrapolation_time": (0.0, 0.1), "ip_buffer_lead": (0.0, 0.04),
    }

    @property
    def ip_buffer_periods(self) -> int:
        """ip_buffer_lead in SYNC periods (the records sent ahead; the drives' buffer depth follows it)."""
        return round(self.ip_buffer_lead / self.sync_period)

    @classmethod
    def from_parameters(cls, params: Mapping[str, Any]) -> "BridgeConfig":
        known = {f for f in cls.__dataclass_fields__}
        values: dict[str, Any] = {}
        for key in known:
            if key not in params:
                continue
            value = params[key]
            default = getattr(cls, key)
            if isinstance(default, str):
                if not isinstance(value, str) or not (value or key in OPTIONAL_STRINGS):
                    raise ConfigError(f"{key}: expected a non-empty string, got {value!r}")
            elif isinstance(default, tuple):
                if not isinstance(value, (list, tuple)) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                                    for v in value):
                    raise ConfigError(f"{key}: expected a list of integers, got {value!r}")
                value = tuple(value)
            else:
                value = typed_value(key, value, default, cls.RANGES)
            values[key] = value
        config = cls(**values)
        if len(config.node_ids) != 4 or len(set(config.node_ids)) != 4 or not all(1 <= n <= 127 for n in config.node_ids):
            raise ConfigError(f"node_ids: expected 4 distinct ids in 1..127, got {list(config.node_ids)}")
        if config.interface not in INTERFACES:
            raise ConfigError(f"interface: '{config.interface}' is not one of {', '.join(INTERFACES)}")
        if config.simulate and config.interface != "virtual":
            raise ConfigError("simulate: the simulated drives need interface 'virtual'")
        if config.feedforward not in FEEDFORWARD_MODES:
            raise ConfigError(f"feedforward: expected one of {', '.join(FEEDFORWARD_MODES)}, got '{config.feedforward}'")
        if config.heartbeat_timeout <= config.heartbeat_period:
            raise ConfigError("heartbeat_timeout: must exceed heartbeat_period")
        if config.master_node_id in config.node_ids:
            raise ConfigError(f"master_node_id: {config.master_node_id} is also a drive's node id")
        if config.master_heartbeat_period > 0 and config.master_heartbeat_timeout <= config.master_heartbeat_period:
            raise ConfigError("master_heartbeat_timeout: must exceed master_heartbeat_period")
        if config.rpdo_timeout and config.rpdo_timeout < 2 * config.sync_period:
            raise ConfigError("rpdo_timeout: must be 0 (off) or at least two sync periods")
        if config.trace_file and not config.trace_file.endswith((".log", ".asc", ".blf")):
            raise ConfigError(f"trace_file: '{config.trace_file}' must end in .log (candump), .asc or .blf")
        if config.busy_wait >= config.sync_period:
            raise ConfigError("busy_wait: must be shorter than sync_period")
        if config.drive_mode not in DRIVE_MODES:
            raise ConfigError(f"drive_mode: expected one of {', '.join(DRIVE_MODES)}, got '{config.drive_mode}'")
        lead = config.ip_buffer_periods
        if config.drive_mode == "ip_buffered" and not 1 <= lead <= ip_buffer.MAX_BUFFER_SIZE - BUFFER_MARGIN:
            raise ConfigError(f"ip_buffer_lead: {config.ip_buffer_lead} s is {lead} sync periods, expected 1.."
                              f"{ip_buffer.MAX_BUFFER_SIZE - BUFFER_MARGIN}")
        check_sync_source(config)
        if _interpolation_period_code(config.sync_period) is None:
            raise ConfigError(f"sync_period: {config.sync_period} s is not expressible as n * 10^-k s (n <= 255)")
        return config


def load_can_parameters(path=None) -> dict[str, Any]:
    """config/can.yaml (installed, else the source tree's copy) merged over nothing; nested dict."""
    if path is None:
        path = config_path("can.yaml")
        if not path.exists():
            path = _SOURCE_CONFIG / "can.yaml"
    return load_parameters(path)
