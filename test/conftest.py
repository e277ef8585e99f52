"""Test defaults: DDS stays on this host, each test module on a ROS domain of its own."""
import gc
import itertools
import os

from par4_ros.dds_profile import apply_loopback_profile, loopback_profile_active  # noqa: E402 (no ROS)

# Must be set before rclpy is imported anywhere: nothing may multicast off this machine, and with the
# loopback profile (config/fastdds_loopback.xml) no DDS socket listens on another interface either.
if not loopback_profile_active():
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    apply_loopback_profile()
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))

import pytest  # noqa: E402
from hypothesis import settings as hypothesis_settings  # noqa: E402

# Property tests draw the same examples on every run (CI, a user's clone): a failure is reproducible and
# a run cannot fail on a case no earlier run drew. PAR4_HYPOTHESIS=explore draws new ones (to hunt).
hypothesis_settings.register_profile("repeatable", derandomize=True)
hypothesis_settings.register_profile("explore", derandomize=False)
hypothesis_settings.load_profile(os.environ.get("PAR4_HYPOTHESIS", "repeatable"))

# Domains 101..230 (Fast DDS port arithmetic allows up to 232). Two runs at once (other worktrees)
# start from different seeds and step through the range in the same order, so they meet only after
# dozens of modules.
_FIRST_DOMAIN, _DOMAINS = 101, 130
_SEED = int(os.environ["ROS_DOMAIN_ID"]) * 41
_MODULE_INDEX = itertools.count()


@pytest.fixture(scope="module", autouse=True)
def earlier_modules_objects_frozen():
    """The objects the modules before this one left are out of the collector's way while it runs
    (gc.freeze; collected first, given back after it). Without it a full collection scanned them all in
    the middle of a test: 130 ms for 160 000 objects after six modules, about 200 ms late in a run, with
    every thread of this process stopped. That is as long as the stalls that quick-stopped the
    wall-clock drives of in-process masters in CI (186 and 228 ms) on a machine with nothing else to do.
    (The bus process, the node's layout, freezes its own: drives/bus_process.py.) Measured over six
    modules: the longest collection inside a test 225 ms without, and none above the module starts' own
    (65-106 ms, between tests) with it."""
    gc.collect()
    gc.freeze()
    yield
    gc.unfreeze()


@pytest.fixture(scope="module", autouse=True)
def ros_domain():
    """Each test module on a ROS domain of its own, its subprocesses included: a module never sees the
    nodes an earlier module started (and perhaps killed). Fewer remote participants also means fewer
    chances for Fast DDS 2.14's lock-order deadlock between a remote participant's lease check and a
    remote writer's removal (eProsima/Fast-DDS#6502), which hung a whole run here."""
    previous = os.environ["ROS_DOMAIN_ID"]
    domain = _FIRST_DOMAIN + (_SEED + next(_MODULE_INDEX)) % _DOMAINS
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    yield domain
    os.environ["ROS_DOMAIN_ID"] = previous


@pytest.fixture(scope="module")
def ros(ros_domain):
    """rclpy initialised for one test module (real rclpy, in-process), on the module's domain."""
    import rclpy

    rclpy.init()
    yield rclpy
    rclpy.shutdown()


@pytest.fixture
def executor(ros):
    """A multi-threaded executor spinning in a background thread; add nodes to it."""
    import threading

    from rclpy.executors import MultiThreadedExecutor

    executor = MultiThreadedExecutor(num_threads=4)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield executor
    executor.shutdown(timeout_sec=2.0)
    for node in list(executor.get_nodes()):
        executor.remove_node(node)
        node.destroy_node()
    thread.join(timeout=2.0)



@pytest.fixture(scope="session")
def ros2_cli(tmp_path_factory):
    """The real ROS 2 command line (test/ros2_cli.py), installed into build/ros2-cli once; the test
    skips, saying why, where ../shared/ros2-cli does not exist."""
    import ros2_cli as cli

    try:
        env_sh = cli.install()
    except cli.Ros2CliUnavailable as reason:
        pytest.skip(str(reason))
    return cli.Ros2Cli(cli.environment(env_sh), tmp_path_factory.mktemp("ros2_cli"))
