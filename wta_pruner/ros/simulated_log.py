"""The demo log: :mod:`wta_pruner.workbench.simulation` written as a rosbag2-style MCAP file."""

import heapq

from wta_pruner.workbench.simulation import simulate, SimulationConfig
from wta_pruner.ros.conversions import forecast_frame_to_msg, track_frame_to_msg
from wta_pruner.ros.log_data import DEFAULT_TRACK_TOPIC
from wta_pruner.ros.mcap_log import LogWriter
from wta_pruner.ros.node import DEFAULT_INPUT_TOPIC


def write_simulated_log(path: str, config: SimulationConfig = SimulationConfig(),
                        forecast_topic: str = DEFAULT_INPUT_TOPIC,
                        track_topic: str = DEFAULT_TRACK_TOPIC) -> str:
    """
    Simulate ``config`` and write tracks and forecasts in time order; returns a summary.

    Log and publish times equal header stamps, so a replay reproduces the timing the
    forecasts were made at.
    """
    sim = simulate(config)
    frames = heapq.merge(
        ((frame.stamp_ns, 0, track_topic, frame) for frame in sim.tracks),
        ((frame.stamp_ns, 1, forecast_topic, frame) for frame in sim.forecasts))
    agents = 0
    with LogWriter(path) as writer:
        for stamp_ns, kind, topic, frame in frames:
            if kind == 0:
                msg = track_frame_to_msg(frame, config.frame_id)
            else:
                msg = forecast_frame_to_msg(frame, config.frame_id)
                agents += len(frame.agent_ids)
            writer.write(topic, msg, stamp_ns, stamp_ns)
    return (f'wrote {path}: {len(sim.forecasts)} forecast messages ({agents} agent forecasts, '
            f'K=64, T={config.num_steps}) on {forecast_topic}, {len(sim.tracks)} track '
            f'messages on {track_topic}, seed {config.seed}')
