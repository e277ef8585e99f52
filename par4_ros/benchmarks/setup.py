"""How long `make setup` takes when nothing changed (goal: under 10 s)."""
import pathlib
import subprocess
import time

from . import Figure

TOP = pathlib.Path(__file__).resolve().parents[2]


def run() -> list[Figure]:
    script = TOP / "tools" / "setup.sh"
    if not script.exists():  # installed elsewhere, not a source checkout
        return []
    start = time.perf_counter()
    subprocess.run(["bash", str(script)], check=True, capture_output=True)
    return [Figure("setup_rerun_s", time.perf_counter() - start, "s", "tools/setup.sh with nothing changed")]
