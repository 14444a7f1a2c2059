"""
Simulated data as ROS messages: the demo log, and synthetic ForecastArrays.

The demo log is :mod:`wta_pruner.tooling.simulation` written as a rosbag2-style MCAP
file; :func:`forecast_message` wraps :mod:`wta_pruner.tooling.synthetic` forecasts.
"""

import heapq

import numpy as np

from wta_pruner.ros.conversions import (agent_forecast, duration_from_ns, forecast_frame_to_msg,
                                        pose_from_xy_heading, time_from_ns, track_frame_to_msg)
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC
from wta_pruner.tooling.log_data import DEFAULT_TRACK_TOPIC
from wta_pruner.tooling.mcap_log import LogWriter
from wta_pruner.tooling.simulation import simulate, SimulationConfig
from wta_pruner.tooling.synthetic import STEP_S, synthetic_forecasts
from wta_pruner_msgs.msg import ForecastArray


def write_simulated_log(path: str, config: SimulationConfig = SimulationConfig(),
                        forecast_topic: str = DEFAULT_INPUT_TOPIC,
                        track_topic: str = DEFAULT_TRACK_TOPIC,
                        counts: dict = None) -> str:
    """
    Simulate ``config`` and write tracks and forecasts in time order; returns a summary.

    Log and publish times equal header stamps, so a replay reproduces the timing the
    forecasts were made at. ``counts`` gets the forecast messages written.
    """
    sim = simulate(config)
    if counts is not None:
        counts['forecasts'] = len(sim.forecasts)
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


def forecast_message(num_agents: int, num_steps: int, seed: int, stamp_ns: int = 0):
    """Build a ForecastArray of synthetic forecasts with covariances (K = 64, 0.1 s)."""
    positions, probabilities, covariances, current, headings = synthetic_forecasts(
        np.random.default_rng(seed), num_agents, num_steps=num_steps)
    step = duration_from_ns(int(STEP_S * 1e9))
    agents = [agent_forecast(f'agent_{i}', 1, pose_from_xy_heading(*current[i], headings[i]),
                             step, positions[i], probabilities[i], covariances[i])
              for i in range(num_agents)]
    msg = ForecastArray(agents=agents, selection='')
    msg.header.frame_id = 'map'
    msg.header.stamp = time_from_ns(stamp_ns)
    return msg


def predicted_objects_message(num_objects: int, num_steps: int, seed: int,
                              stamp_ns: int = 0) -> bytes:
    """
    Return the CDR bytes of PredictedObjects of synthetic forecasts (K = 64, 0.1 s).

    The forecasts of :func:`forecast_message` as a learned predictor publishes them: 64
    paths per object, headings along the path, vehicles.
    """
    from wta_pruner.ros.forecast_cdr import Duration, Header, Point, Pose, Quaternion, Time
    from wta_pruner.ros.predicted_objects_cdr import (AgentSource, AutowareOutput,
                                                      encode_predicted_objects)
    positions, probabilities, _, current, headings = synthetic_forecasts(
        np.random.default_rng(seed), num_objects, num_steps=num_steps)
    step = Duration(0, int(STEP_S * 1e9))
    output = AutowareOutput()
    objects = [
        output.agent(AgentSource(f'agent_{i}', 1, Pose(
            Point(float(current[i, 0]), float(current[i, 1]), 0.0),
            Quaternion(0.0, 0.0, float(np.sin(headings[i] / 2)),
                       float(np.cos(headings[i] / 2)))), step),
            positions[i] - current[i], probabilities[i], None)
        for i in range(num_objects)]
    stamp = time_from_ns(stamp_ns)
    return encode_predicted_objects(Header(Time(stamp.sec, stamp.nanosec), 'map'), objects)
