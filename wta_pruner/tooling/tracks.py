"""Observed tracks, and the ground-truth futures of forecasts that follow from them."""

from collections import defaultdict
from typing import Iterable, Sequence

import numpy as np


class TrackHistory:
    """
    Positions of every agent over time, filled from observation frames.

    Times are integer nanoseconds. A forecast step is matched to an observation of
    the same agent within ``tolerance_ns``; a step with no such observation is
    marked invalid rather than interpolated.
    """

    def __init__(self) -> None:
        self._pending = defaultdict(list)
        self._times = {}
        self._positions = {}

    def add_frame(self, stamp_ns: int, agent_ids: Sequence[str], positions: np.ndarray) -> None:
        """Record the (N, 2) positions of ``agent_ids`` observed at ``stamp_ns``."""
        positions = np.asarray(positions, dtype=np.float64).reshape(len(agent_ids), 2)
        for agent_id, position in zip(agent_ids, positions):
            self._pending[agent_id].append((stamp_ns, position[0], position[1]))
        self._times.clear()

    def _compile(self) -> None:
        if self._times:
            return
        for agent_id, rows in self._pending.items():
            rows = sorted(rows)
            self._times[agent_id] = np.array([row[0] for row in rows], dtype=np.int64)
            self._positions[agent_id] = np.array([row[1:] for row in rows], dtype=np.float64)

    @property
    def agent_ids(self) -> list:
        """Every agent seen so far."""
        return list(self._pending)

    def futures(self, agent_ids: Iterable[str], stamp_ns: int, step_ns: int, num_steps: int,
                tolerance_ns: int = None) -> tuple:
        """Ground truth (N, T, 2) and validity (N, T) at stamp + s * step, s = 1..T."""
        self._compile()
        agent_ids = list(agent_ids)
        if tolerance_ns is None:
            tolerance_ns = max(step_ns // 10, 1)
        wanted = stamp_ns + step_ns * np.arange(1, num_steps + 1, dtype=np.int64)
        truth = np.zeros((len(agent_ids), num_steps, 2))
        valid = np.zeros((len(agent_ids), num_steps), dtype=bool)
        for row, agent_id in enumerate(agent_ids):
            times = self._times.get(agent_id)
            if times is None or times.size == 0:
                continue
            index = np.clip(np.searchsorted(times, wanted), 0, times.size - 1)
            previous = np.clip(index - 1, 0, times.size - 1)
            nearer = np.where(np.abs(times[previous] - wanted) < np.abs(times[index] - wanted),
                              previous, index)
            valid[row] = np.abs(times[nearer] - wanted) <= tolerance_ns
            truth[row] = self._positions[agent_id][nearer]
        return truth, valid
