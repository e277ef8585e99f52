"""Start par4_ros executables as separate processes and stop them cleanly (no ROS imports).

Each process gets a session of its own (setsid), so a signal to its group reaches it even from a
non-interactive shell, and Ctrl-C in the terminal is handled once, by the caller.
"""
from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

PACKAGE = "par4_ros"


def executable_path(name: str) -> list[str]:
    """Command that starts a par4_ros executable: lib/par4_ros/<name> where `ros2 run` finds it."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        candidate = pathlib.Path(prefix, "lib", PACKAGE, name)
        if prefix and candidate.is_file() and os.access(candidate, os.X_OK):
            return [str(candidate)]
    raise FileNotFoundError(f"executable '{name}' of {PACKAGE} not found under AMENT_PREFIX_PATH "
                            "(build with colcon and source install/setup.bash, or use `make run`)")


@dataclass
class ManagedProcess:
    name: str
    command: list[str]
    log_path: pathlib.Path
    process: subprocess.Popen | None = field(default=None, repr=False)

    def start(self, env: dict[str, str] | None = None) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "wb")
        self.process = subprocess.Popen(self.command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                        env=env, start_new_session=True)
        log.close()

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int | None:
        """Signal the process group, wait, escalate to SIGKILL if it does not end in time."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            for signal_to_send, wait in ((sig, timeout), (signal.SIGKILL, 2.0)):
                try:
                    os.killpg(self.process.pid, signal_to_send)
                except ProcessLookupError:
                    break
                try:
                    self.process.wait(timeout=wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        return self.process.returncode

    def tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def ros_args(namespace: str = "", params_files: list[str] | None = None,
             parameters: dict[str, object] | None = None) -> list[str]:
    """--ros-args for a node: namespace, params files, single parameter overrides."""
    args = ["--ros-args"]
    if namespace:
        args += ["-r", f"__ns:={namespace if namespace.startswith('/') else '/' + namespace}"]
    for path in params_files or []:
        args += ["--params-file", str(path)]
    for name, value in (parameters or {}).items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        args += ["-p", f"{name}:={text}"]
    return args


def wait_until(predicate, timeout: float, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def python_module_command(module: str) -> list[str]:
    """Fallback when not installed: run a node module with this interpreter."""
    return [sys.executable, "-m", module]
