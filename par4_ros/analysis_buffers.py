"""Time-ordered buffers of the streaming analysis (par4_ros.analysis_stream): rows or numpy columns
ordered by a time key, windows found by bisection, old entries dropped from the front, so that a
stream holds a few cycles' worth whatever the length of the bag.

No ROS.
"""
from __future__ import annotations

import bisect

import numpy as np


class TimeRows:
    """Rows ordered by a time key; windows by bisection, old rows dropped from the front."""

    def __init__(self) -> None:
        self.keys: list[float] = []
        self.rows: list = []
        self.first = 0

    def add(self, key: float, row) -> None:
        if not self.keys or key >= self.keys[-1]:
            self.keys.append(key)
            self.rows.append(row)
        else:   # out of order (rare): keep the order, equal keys in arrival order
            index = bisect.bisect_right(self.keys, key, self.first)
            self.keys.insert(index, key)
            self.rows.insert(index, row)

    def window(self, lo: float, hi: float) -> list:
        return self.window_keys(lo, hi)[1]

    def window_keys(self, lo: float, hi: float) -> tuple[list[float], list]:
        i = bisect.bisect_left(self.keys, lo, self.first)
        j = bisect.bisect_right(self.keys, hi, self.first)
        return self.keys[i:j], self.rows[i:j]

    def trim(self, before: float) -> None:
        self.first = max(self.first, bisect.bisect_left(self.keys, before, self.first))
        if self.first > 4096 and self.first * 2 > len(self.keys):
            del self.keys[:self.first]
            del self.rows[:self.first]
            self.first = 0

    def __len__(self) -> int:
        return len(self.keys) - self.first


class TimeColumns:
    """Samples ordered by a time key, as numpy columns: batches appended (merged when they reach
    back in time; equal keys stay in arrival order), windows by bisection, old samples dropped."""

    def __init__(self, **widths: int) -> None:
        self.keys = np.zeros(0)
        self.columns = {name: np.zeros((0, width)) if width else np.zeros(0) for name, width in widths.items()}

    def extend(self, keys: np.ndarray, **columns: np.ndarray) -> None:
        if not keys.size:
            return
        merged = np.concatenate((self.keys, keys))
        order = None
        if np.any(np.diff(merged[max(self.keys.size - 1, 0):]) < 0):
            order = np.argsort(merged, kind="stable")
            merged = merged[order]
        self.keys = merged
        for name, values in columns.items():
            joined = np.concatenate((self.columns[name], values))
            self.columns[name] = joined if order is None else joined[order]

    def span(self, lo: float, hi: float) -> slice:
        return slice(int(np.searchsorted(self.keys, lo, side="left")),
                     int(np.searchsorted(self.keys, hi, side="right")))

    def trim(self, before: float) -> None:
        first = int(np.searchsorted(self.keys, before, side="left"))
        if first:
            self.keys = self.keys[first:]
            for name, values in self.columns.items():
                self.columns[name] = values[first:]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return int(self.keys.size)


__all__ = ["TimeColumns", "TimeRows"]
