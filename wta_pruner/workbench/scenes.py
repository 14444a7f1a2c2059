"""
Tracks of one scene on a common time grid, and the forecast instants they allow.

A scene's tracks (uniformly sampled, see :mod:`wta_pruner.workbench.datasets`) become one
dense (agents, grid steps, 2) array with NaN where an agent is not observed. From it
come the observed states at every grid step and every (agent, step) that has a full
history of H consecutive observations ending there: the forecast instants.
"""

from dataclasses import dataclass
from typing import List

import numpy as np


@dataclass
class SceneGrid:
    """A scene's tracks on one grid; ``positions[a, g]`` is NaN where a is unobserved."""

    scene: str
    step_s: float
    start_s: float
    agent_ids: List[str]
    agent_types: np.ndarray  # (A,) uint8
    positions: np.ndarray  # (A, G, 2)

    @property
    def num_steps(self) -> int:
        """Count G, the grid steps."""
        return self.positions.shape[1]

    @property
    def observed(self) -> np.ndarray:
        """Mark (A, G) where an agent has a position."""
        return ~np.isnan(self.positions[..., 0])

    def velocities(self) -> np.ndarray:
        """Differentiate to (A, G, 2) velocities: backward, else forward, else zero."""
        backward = np.full_like(self.positions, np.nan)
        backward[:, 1:] = (self.positions[:, 1:] - self.positions[:, :-1]) / self.step_s
        forward = np.full_like(self.positions, np.nan)
        forward[:, :-1] = backward[:, 1:]
        velocity = np.where(np.isnan(backward), forward, backward)
        return np.nan_to_num(velocity)

    def forecast_instants(self, history_steps: int) -> tuple:
        """Find (agent rows, grid columns) with H observed steps ending at the column."""
        observed = self.observed.astype(np.int64)
        runs = np.cumsum(observed, axis=1)
        shifted = np.zeros_like(runs)
        shifted[:, history_steps:] = runs[:, :-history_steps]
        full = (runs - shifted) == history_steps
        full[:, :history_steps - 1] = False
        return np.nonzero(full)

    def histories(self, rows: np.ndarray, columns: np.ndarray, history_steps: int) -> np.ndarray:
        """Gather the (W, H, 2) observed positions ending at each (row, column)."""
        offsets = np.arange(-history_steps + 1, 1)
        return self.positions[rows[:, None], columns[:, None] + offsets[None, :]]


def scene_grid(tracks, step_s: float) -> SceneGrid:
    """Place the tracks of one scene on the grid of multiples of ``step_s``."""
    if not tracks:
        raise ValueError('a scene needs at least one track')
    ids = []
    types = []
    index_of = {}
    for track in tracks:
        if track.agent_id not in index_of:
            index_of[track.agent_id] = len(ids)
            ids.append(track.agent_id)
            types.append(track.agent_type)
    cells = [np.rint(track.times / step_s).astype(np.int64) for track in tracks]
    first = min(int(c.min()) for c in cells)
    last = max(int(c.max()) for c in cells)
    positions = np.full((len(ids), last - first + 1, 2), np.nan)
    for track, cell in zip(tracks, cells):
        positions[index_of[track.agent_id], cell - first] = track.positions
    return SceneGrid(scene=tracks[0].scene, step_s=step_s, start_s=first * step_s,
                     agent_ids=ids, agent_types=np.asarray(types, dtype=np.uint8),
                     positions=positions)
