"""An rclpy executor spun in a thread of the test's own, stopped without rclpy's shutdown race.

Executor.shutdown() destroys the executor's guard conditions; a spin() still inside its wait in another
thread then fails there ("AttributeError: 'NoneType' object has no attribute 'handle'", reported by
pytest as a PytestUnhandledThreadExceptionWarning in a few tests of each run). Here the thread spins
with spin_once until asked to stop, and stop() joins it before it shuts the executor down."""
import threading

__all__ = ["BackgroundSpin"]


class BackgroundSpin:
    def __init__(self, executor, wait: float = 0.05):
        self.executor = executor
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(wait,), name="spin", daemon=True)
        self._thread.start()

    def _run(self, wait: float) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=wait)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop spinning (the thread joined, at most `timeout` s), then shut the executor down."""
        self._stop.set()
        self._thread.join(timeout)
        self.executor.shutdown(timeout_sec=2.0)
