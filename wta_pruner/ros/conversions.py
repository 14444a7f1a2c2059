"""
Between wta_pruner_msgs messages and numpy arrays, without per-element Python work.

AgentForecast carries each mode's steps as float32 offsets from its float64
``current_pose``: :func:`agent_forecast` takes positions in the frame and writes the
offsets (taken in float64), :func:`forecast_positions` reads positions back in float64,
so map coordinates of millions of metres lose nothing.

``float32[]`` fields are ``array.array('f')`` in rclpy: reading them with
``np.frombuffer`` is a view, and filling them from ``array.array`` bytes is about 100x
faster than assigning a numpy array (the generated setter checks numpy element by
element; ../shared/docs/ros2-from-pypi.md).
"""

import array
import math

from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Pose
import numpy as np
from std_msgs.msg import Header

from wta_pruner.pruner.pipeline import yaw
from wta_pruner_msgs.msg import AgentForecast, AgentStateArray, ForecastArray


def float32_field(values) -> array.array:
    """Flatten ``values`` into an ``array.array('f')`` for a float32[] field."""
    field = array.array('f')
    field.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return field


def float64_field(values) -> array.array:
    """Flatten ``values`` into an ``array.array('d')`` for a float64[] field."""
    field = array.array('d')
    field.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return field


def uint8_field(values) -> array.array:
    """Pack ``values`` into an ``array.array('B')`` for a uint8[] field."""
    return array.array('B', np.ascontiguousarray(values, dtype=np.uint8).tobytes())


def float32_values(field) -> np.ndarray:
    """Return a read-only float32 view of a float32[] field."""
    return _values(field, np.float32)


def float64_values(field) -> np.ndarray:
    """Return a read-only float64 view of a float64[] field."""
    return _values(field, np.float64)


def _values(field, dtype) -> np.ndarray:
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=dtype) if len(field) else np.zeros(0, dtype)
    return np.asarray(field, dtype=dtype)


def pose_values(pose) -> tuple:
    """Return a Pose as the 7 floats (x, y, z, qx, qy, qz, qw)."""
    p, q = pose.position, pose.orientation
    return (p.x, p.y, p.z, q.x, q.y, q.z, q.w)


def forecast_positions(agent) -> np.ndarray:
    """
    Return an AgentForecast's positions in the frame, (K, T, 2) float64.

    ``agent`` is an AgentForecast or anything with its fields; ValueError when the
    offsets do not fit the declared K and T.
    """
    offsets = float32_values(agent.offsets)
    if offsets.size != 2 * agent.num_modes * agent.num_steps:
        raise ValueError(f'agent {agent.agent_id!r}: {offsets.size} offset values for '
                         f'K={agent.num_modes}, T={agent.num_steps}')
    origin = np.array([agent.current_pose.position.x, agent.current_pose.position.y],
                      dtype=np.float64)
    return origin + offsets.reshape(agent.num_modes, agent.num_steps, 2)


def stamp_to_ns(stamp) -> int:
    """Return the nanoseconds of a builtin_interfaces Time or Duration."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_from_ns(nanoseconds: int) -> Time:
    """Make a builtin_interfaces Time from nanoseconds."""
    return Time(sec=int(nanoseconds // 1_000_000_000), nanosec=int(nanoseconds % 1_000_000_000))


def duration_from_ns(nanoseconds: int) -> Duration:
    """Make a builtin_interfaces Duration from nanoseconds (>= 0)."""
    return Duration(sec=int(nanoseconds // 1_000_000_000),
                    nanosec=int(nanoseconds % 1_000_000_000))


def pose_from_xy_heading(x: float, y: float, heading: float) -> Pose:
    """Make a planar pose: position (x, y, 0), rotated by ``heading`` about z."""
    pose = Pose()
    pose.position.x = float(x)
    pose.position.y = float(y)
    pose.orientation.z = math.sin(0.5 * heading)
    pose.orientation.w = math.cos(0.5 * heading)
    return pose


def heading_of(pose: Pose) -> float:
    """Return the yaw of a pose's orientation, in radians (as the pipeline computes it)."""
    q = pose.orientation
    return float(yaw(np.array([q.x, q.y, q.z, q.w])))


def agent_forecast(agent_id: str, agent_type: int, current_pose: Pose, time_step: Duration,
                   positions: np.ndarray, probabilities: np.ndarray,
                   covariances=None) -> AgentForecast:
    """
    Build an AgentForecast from (K, T, 2) positions in the frame, (K,) weights, covs.

    The offsets from ``current_pose`` are taken in float64; ``covariances`` (K, T, 3) or
    None.
    """
    origin = np.array([current_pose.position.x, current_pose.position.y], dtype=np.float64)
    offsets = np.asarray(positions, dtype=np.float64) - origin
    return agent_forecast_from_offsets(agent_id, agent_type, current_pose, time_step,
                                       offsets, probabilities, covariances)


def agent_forecast_from_offsets(agent_id: str, agent_type: int, current_pose: Pose,
                                time_step: Duration, offsets: np.ndarray,
                                probabilities: np.ndarray, covariances=None) -> AgentForecast:
    """Build an AgentForecast from (K, T, 2) offsets from ``current_pose``, weights, covs."""
    num_modes, num_steps = offsets.shape[:2]
    return AgentForecast(
        agent_id=agent_id, agent_type=int(agent_type), current_pose=current_pose,
        num_modes=int(num_modes), num_steps=int(num_steps), time_step=time_step,
        offsets=float32_field(offsets),
        covariances=float32_field(() if covariances is None else covariances),
        probabilities=float32_field(probabilities))


def forecast_frame_to_msg(frame, frame_id: str) -> ForecastArray:
    """Build a ForecastArray from a :class:`wta_pruner.tooling.simulation.ForecastFrame`."""
    step = duration_from_ns(frame.step_ns)
    agents = [
        agent_forecast(agent_id, agent_type, pose_from_xy_heading(*pose), step, positions,
                       probabilities, covariances)
        for agent_id, agent_type, pose, positions, probabilities, covariances in zip(
            frame.agent_ids, frame.agent_types, frame.poses, frame.positions,
            frame.probabilities, frame.covariances)
    ]
    return ForecastArray(header=Header(stamp=time_from_ns(frame.stamp_ns), frame_id=frame_id),
                         agents=agents, selection='')


def track_frame_to_msg(frame, frame_id: str) -> AgentStateArray:
    """Build an AgentStateArray from a :class:`wta_pruner.tooling.simulation.TrackFrame`."""
    return AgentStateArray(
        header=Header(stamp=time_from_ns(frame.stamp_ns), frame_id=frame_id),
        agent_ids=list(frame.agent_ids),
        agent_types=uint8_field(frame.agent_types),
        positions=float64_field(frame.positions),
        velocities=float32_field(frame.velocities),
        headings=float32_field(frame.headings))


def agent_state_positions(msg: AgentStateArray) -> np.ndarray:
    """Return the (N, 2) positions of an AgentStateArray; ValueError on a bad length."""
    positions = float64_values(msg.positions)
    if positions.size != 2 * len(msg.agent_ids):
        raise ValueError(f'AgentStateArray has {len(msg.agent_ids)} ids but '
                         f'{positions.size} position values')
    return positions.reshape(-1, 2)
