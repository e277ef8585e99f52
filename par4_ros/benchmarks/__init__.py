"""Benchmarks run by `make bench` (par4_bench). Each module here defines run() -> list of Figure."""
from dataclasses import dataclass


@dataclass(frozen=True)
class Figure:
    name: str
    value: float
    unit: str
    note: str = ""  # what the figure depends on (limits, jerk, clearance, ...)
