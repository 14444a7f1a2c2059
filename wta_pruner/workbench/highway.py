"""
Synthetic highway traffic: vehicles at highway speed that keep their lane or change it.

No real vehicle tracks are shipped with this project, so this is what the vehicle
results are measured on; it is a simulation, not data. A straight road of ``lanes``
lanes 3.5 m wide; vehicles enter at random times with speeds of 25-36 m/s and, while on
the road, repeatedly choose (every 3-6 s) to keep the lane (55 %), change to a
neighbouring lane (30 %, a smooth 4 s manoeuvre) or brake or accelerate at up to
2 m/s^2 (15 %, for 2-3 s); positions at 10 Hz with 5 cm noise. A scene of
``duration_s`` seconds; split by time for training, validation and testing, so later
traffic is forecast by a model that saw only earlier traffic.
"""

import numpy as np

from wta_pruner.workbench.datasets import Track

LANE_WIDTH_M = 3.5
STEP_S = 0.1
VEHICLE = 1


def highway_tracks(seed: int = 0, duration_s: float = 600.0, lanes: int = 3,
                   vehicles_per_minute: float = 40.0, track_s: float = 20.0) -> list:
    """Return the tracks (:class:`~wta_pruner.workbench.datasets.Track`) of one scene."""
    rng = np.random.default_rng(seed)
    count = int(vehicles_per_minute * duration_s / 60.0)
    starts = np.sort(rng.uniform(0.0, duration_s - track_s, count))
    steps = int(round(track_s / STEP_S))
    tracks = []
    for index, start in enumerate(starts):
        lane = int(rng.integers(0, lanes))
        speed = rng.uniform(25.0, 36.0)
        x, y = 0.0, lane * LANE_WIDTH_M
        target_y, accel, until = y, 0.0, 0.0
        lateral_from, change_start = y, None
        positions = np.empty((steps, 2))
        for step in range(steps):
            t = step * STEP_S
            if t >= until:  # the next choice
                choice = rng.random()
                accel = 0.0
                if choice < 0.30:
                    options = [lane + d for d in (-1, 1) if 0 <= lane + d < lanes]
                    lane = int(rng.choice(options))
                    lateral_from, target_y, change_start = y, lane * LANE_WIDTH_M, t
                elif choice < 0.45:
                    accel = rng.uniform(-2.0, 2.0)
                until = t + rng.uniform(3.0, 6.0)
            speed = float(np.clip(speed + accel * STEP_S, 15.0, 40.0))
            x += speed * STEP_S
            if change_start is not None:
                progress = min((t - change_start) / 4.0, 1.0)
                y = lateral_from + (target_y - lateral_from) * (3 * progress ** 2
                                                                - 2 * progress ** 3)
            positions[step] = (x, y)
        positions += rng.normal(0.0, 0.05, positions.shape)
        times = np.round((start // STEP_S) * STEP_S + np.arange(steps) * STEP_S, 6)
        tracks.append(Track(agent_id=f'highway/car{index}', agent_type=VEHICLE, times=times,
                            positions=positions, scene='highway'))
    return tracks
