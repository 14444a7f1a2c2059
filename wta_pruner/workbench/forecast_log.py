"""
Logs from recorded tracks: the forecaster's K-mode forecasts with their ground truth.

For every scene, every grid step gets an ``AgentStateArray`` of the observed agents on
the track topic, and every step at which some agent has a full history gets a
``ForecastArray`` on the pruner's input topic. Scenes follow one another in log time
with a gap, so each scene keeps its own clock and ground truth follows from the log.
"""

import numpy as np
from std_msgs.msg import Header

from wta_pruner.ros.conversions import (agent_forecast, duration_from_ns, float32_field,
                                        float64_field, pose_from_xy_heading, time_from_ns,
                                        uint8_field)
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC
from wta_pruner.tooling.log_data import DEFAULT_TRACK_TOPIC
from wta_pruner.tooling.mcap_log import LOG_START_NS, LogWriter
from wta_pruner.workbench.forecaster import local_frames, predict
from wta_pruner.workbench.scenes import scene_grid
from wta_pruner_msgs.msg import AgentStateArray, ForecastArray

SCENE_GAP_S = 10.0
BATCH = 4096


def _group_by_scene(tracks) -> dict:
    scenes = {}
    for track in tracks:
        scenes.setdefault(track.scene, []).append(track)
    return scenes


def state_message(grid, column: int, stamp_ns: int, frame_id: str,
                  velocities: np.ndarray) -> AgentStateArray:
    """Build the AgentStateArray of the agents observed at a grid column."""
    rows = np.flatnonzero(grid.observed[:, column])
    velocity = velocities[rows, column]
    return AgentStateArray(
        header=Header(stamp=time_from_ns(stamp_ns), frame_id=frame_id),
        agent_ids=[grid.agent_ids[r] for r in rows],
        agent_types=uint8_field(grid.agent_types[rows]),
        positions=float64_field(grid.positions[rows, column]),
        velocities=float32_field(velocity),
        headings=float32_field(np.arctan2(velocity[:, 1], velocity[:, 0])))


def forecast_agents(model, agent_ids, agent_types, histories: np.ndarray,
                    time_step) -> list:
    """
    Forecast agents from their world histories (B, H, 2): one AgentForecast each.

    The agent's pose is its last observed position, heading along its local frame's x
    axis (the last displacement); the modes are the model's, in the world frame.
    """
    positions, covariances, probabilities = predict(model, histories)
    _, rotation = local_frames(histories)
    headings = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
    return [agent_forecast(agent_id, int(agent_type),
                           pose_from_xy_heading(history[-1, 0], history[-1, 1], heading),
                           time_step, positions[i], probabilities[i], covariances[i])
            for i, (agent_id, agent_type, history, heading) in enumerate(
                zip(agent_ids, agent_types, histories, headings))]


def write_forecast_log(path: str, model, tracks, frame_id: str = 'map',
                       forecast_topic: str = DEFAULT_INPUT_TOPIC,
                       track_topic: str = DEFAULT_TRACK_TOPIC) -> dict:
    """Forecast every full-history instant of ``tracks`` with ``model``; returns counts."""
    config = model.config
    step_ns = int(round(config.step_s * 1e9))
    time_step = duration_from_ns(step_ns)
    counts = {'scenes': 0, 'forecast_messages': 0, 'agent_forecasts': 0, 'track_messages': 0}
    offset_ns = LOG_START_NS
    with LogWriter(path) as writer:
        for scene, scene_tracks in sorted(_group_by_scene(tracks).items()):
            grid = scene_grid(scene_tracks, config.step_s)
            rows, columns = grid.forecast_instants(config.history_steps)
            by_column = {}
            for start in range(0, len(rows), BATCH):
                r, c = rows[start:start + BATCH], columns[start:start + BATCH]
                agents = forecast_agents(model, [grid.agent_ids[row] for row in r.tolist()],
                                         grid.agent_types[r],
                                         grid.histories(r, c, config.history_steps),
                                         time_step)
                for agent, column in zip(agents, c.tolist()):
                    by_column.setdefault(column, []).append(agent)
            velocities = grid.velocities()
            for column in range(grid.num_steps):
                stamp_ns = offset_ns + column * step_ns
                if grid.observed[:, column].any():
                    writer.write(track_topic, state_message(grid, column, stamp_ns, frame_id,
                                                            velocities), stamp_ns, stamp_ns)
                    counts['track_messages'] += 1
                agents = by_column.get(column)
                if not agents:
                    continue
                msg = ForecastArray(header=Header(stamp=time_from_ns(stamp_ns),
                                                  frame_id=frame_id), agents=agents)
                writer.write(forecast_topic, msg, stamp_ns, stamp_ns)
                counts['forecast_messages'] += 1
                counts['agent_forecasts'] += len(agents)
            counts['scenes'] += 1
            offset_ns += grid.num_steps * step_ns + int(SCENE_GAP_S * 1e9)
    return counts
