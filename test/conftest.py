"""Test defaults: DDS stays on this host, each run on a ROS domain of its own."""
import os

# Must be set before rclpy is imported anywhere: nothing may multicast off this machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def ros():
    """rclpy initialised once for the session (real rclpy, in-process)."""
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

