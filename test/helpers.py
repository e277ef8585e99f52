"""Shared helpers for the rclpy tests (import as `from helpers import wait_for`)."""


def wait_for(future, timeout=5.0):
    """Block until an rclpy future (spun by the executor fixture) is done; return its result."""
    import time

    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            raise TimeoutError("future not done in time")
        time.sleep(0.001)
    return future.result()
