"""
Autoware's ``autoware_perception_msgs/PredictedObjects`` in and out of the pruner.

The package is Autoware's own, imported when it is installed (``available()``); this
project installs no copy of it. What maps to what:

- object ``object_id`` (UUID) <-> ``agent_id``: the 16 bytes as 32 hex digits, and back;
  an ``agent_id`` that is not 32 hex digits becomes the first 16 bytes of its SHA-256
  (one way).
- ``classification`` <-> ``agent_type``: the most probable label; CAR, TRUCK, BUS,
  TRAILER, MOTORCYCLE -> VEHICLE, BICYCLE -> CYCLIST, PEDESTRIAN -> PEDESTRIAN, the
  rest -> UNKNOWN. Objects that came in as PredictedObjects keep their classification
  list, existence probability, shape and initial pose, twist and acceleration (with
  covariances) unchanged; from a ForecastArray, VEHICLE -> CAR, CYCLIST -> BICYCLE,
  PEDESTRIAN -> PEDESTRIAN, UNKNOWN -> UNKNOWN with probability 1, existence 1, zero
  twist and acceleration, a default shape.
- ``predicted_paths`` <-> modes: path k's poses are mode k's steps as they are (x, y
  as positions; Autoware's paths usually start at the current pose), ``time_step``
  the agent's, ``confidence`` <-> probability (renormalised over the kept paths on
  output). Every path of an object must have as many poses (an object whose paths
  differ in length is rejected, ``ragged_paths``) and the first path's time step is
  the object's. An object with a non-finite value among those published as they came
  (pose z and orientations, twist, acceleration, covariances, shape, probabilities) is
  rejected (``non_finite_object``): nothing non-finite is published.
- Bounds: the released type bounds neither paths per object nor poses per path, so a
  K = 64 input comes in whole. Where an installed type does bound them (the older
  autoware_auto_perception_msgs had 10 paths of 100 poses), the output keeps the most
  probable paths up to the bound, renormalised, and cuts each path at the bound,
  counted in ``truncated``.
- Poses: a kept path that is an input path (greedy, NMS) gets its input poses back
  exactly, orientation and z included; a merged path gets its heading from its own
  direction of travel and the initial pose's z.
- Lost: PredictedPaths carry no covariances, so merged and kept covariances are not
  published; the output's ``selection`` text has no field (it is on ``/diagnostics``
  and in the node's log only).
"""

import hashlib
import math
from typing import Optional

from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Pose
import numpy as np

from wta_pruner.pruner.validation import NON_FINITE_OBJECT, RAGGED_PATHS
from wta_pruner.ros.forecast_cdr import DecodedAgent, DecodedForecastArray

try:
    from autoware_perception_msgs.msg import (ObjectClassification, PredictedObject,
                                              PredictedObjectKinematics, PredictedObjects,
                                              PredictedPath)
except ImportError:  # not an Autoware machine: ForecastArray only
    ObjectClassification = PredictedObject = PredictedObjectKinematics = None
    PredictedObjects = PredictedPath = None

UNKNOWN, VEHICLE, PEDESTRIAN, CYCLIST = 0, 1, 2, 3  # AgentForecast.agent_type
# ObjectClassification labels: UNKNOWN 0, CAR 1, TRUCK 2, BUS 3, TRAILER 4, MOTORCYCLE 5,
# BICYCLE 6, PEDESTRIAN 7, ANIMAL 8, HAZARD 9, OVER_DRIVABLE 10, UNDER_DRIVABLE 11.
LABEL_TO_AGENT_TYPE = {1: VEHICLE, 2: VEHICLE, 3: VEHICLE, 4: VEHICLE, 5: VEHICLE,
                       6: CYCLIST, 7: PEDESTRIAN}
AGENT_TYPE_TO_LABEL = {UNKNOWN: 0, VEHICLE: 1, PEDESTRIAN: 7, CYCLIST: 6}


def available() -> bool:
    """Return true when autoware_perception_msgs can be imported."""
    return PredictedObjects is not None


def require() -> None:
    """Raise RuntimeError with what to install when autoware_perception_msgs is missing."""
    if not available():
        raise RuntimeError('autoware_perception_msgs is not installed (on Jazzy: apt install '
                           'ros-jazzy-autoware-perception-msgs, then source it)')


def sequence_bound(message_class, field: str) -> Optional[int]:
    """Return the upper bound of a sequence field of a message class, or None if unbounded."""
    text = message_class.get_fields_and_field_types()[field]
    if text.startswith('sequence<') and text.count(',') == 1:
        return int(text[:-1].split(',')[1])
    return None


def uuid_to_agent_id(uuid) -> str:
    """Return a UUID's 16 bytes as 32 hex digits."""
    return bytes(uuid.uuid).hex()


def agent_id_to_uuid_bytes(agent_id: str) -> bytes:
    """
    Return the UUID bytes of an agent id: its 32 lowercase hex digits, else a hash of it.

    Only lowercase hex is read back (what :func:`uuid_to_agent_id` writes), so ids that
    differ only in case stay different objects.
    """
    if len(agent_id) == 32 and all(c in '0123456789abcdef' for c in agent_id):
        return bytes.fromhex(agent_id)
    return hashlib.sha256(agent_id.encode('utf-8')).digest()[:16]


def agent_type_of(classification) -> int:
    """Return the AgentForecast type of the most probable label (ties: the first)."""
    if not classification:
        return UNKNOWN
    best = max(range(len(classification)), key=lambda i: (classification[i].probability, -i))
    return LABEL_TO_AGENT_TYPE.get(int(classification[best].label), UNKNOWN)


class ObjectAgent(DecodedAgent):
    """One PredictedObject read as an agent: the agent fields and the object it came from."""

    __slots__ = ('source', 'orientations', 'heights', 'rejection')


def _carried_values(obj) -> np.ndarray:
    """Every number of an object that is published as it came: must all be finite."""
    kinematics = obj.kinematics
    twist = kinematics.initial_twist_with_covariance
    accel = kinematics.initial_acceleration_with_covariance
    vectors = (twist.twist.linear, twist.twist.angular, accel.accel.linear,
               accel.accel.angular, obj.shape.dimensions)
    return np.concatenate([
        [obj.existence_probability], [c.probability for c in obj.classification],
        np.asarray(kinematics.initial_pose_with_covariance.covariance, np.float64),
        np.asarray(twist.covariance, np.float64), np.asarray(accel.covariance, np.float64),
        [value for v in vectors for value in (v.x, v.y, v.z)],
        [value for p in obj.shape.footprint.points for value in (p.x, p.y, p.z)]])


def decode_predicted_objects(msg) -> DecodedForecastArray:
    """
    Read a PredictedObjects message as the pruner's agents (one Python step per pose).

    Each agent keeps its object (``source``), and its paths' orientations (K*T*4) and
    heights (K*T) for the kept paths of the output.
    """
    agents = []
    for obj in msg.objects:
        paths = obj.kinematics.predicted_paths
        poses = [pose for path in paths for pose in path.path]
        steps = len(paths[0].path) if paths else 0
        start = obj.kinematics.initial_pose_with_covariance.pose
        # Offsets from the initial pose, in float64: exact at map coordinates.
        offsets = (np.array([(p.position.x, p.position.y) for p in poses], np.float64)
                   .reshape(-1, 2) - (start.position.x, start.position.y)).reshape(-1)
        agent = ObjectAgent(
            uuid_to_agent_id(obj.object_id), agent_type_of(obj.classification),
            start, len(paths), steps, paths[0].time_step if paths else Duration(), offsets,
            np.zeros(0, np.float32), np.array([path.confidence for path in paths], np.float32))
        agent.source = obj
        agent.orientations = np.array([(p.orientation.x, p.orientation.y, p.orientation.z,
                                        p.orientation.w) for p in poses], np.float64)
        agent.heights = np.array([p.position.z for p in poses], np.float64)
        agent.rejection = None
        if any(len(path.path) != steps for path in paths):
            agent.rejection = RAGGED_PATHS
        elif not (np.isfinite(agent.orientations).all() and np.isfinite(agent.heights).all()
                  and np.isfinite(_carried_values(obj)).all()):
            agent.rejection = NON_FINITE_OBJECT  # x, y and the pose: the usual checks
        agents.append(agent)
    return DecodedForecastArray(msg.header, agents, '')


def _travel_headings(positions: np.ndarray, start) -> np.ndarray:
    """Yaw (M, T) of each step's direction of travel; the last step keeps the one before."""
    origin = np.broadcast_to(np.array([start.x, start.y], np.float64), positions[:, :1].shape)
    previous = np.concatenate([origin, positions[:, :-1]], axis=1)
    delta = positions - previous
    return np.arctan2(delta[..., 1], delta[..., 0])


def _pose(x: float, y: float, z: float, orientation) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = float(x), float(y), float(z)
    q = pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in orientation)
    return pose


class AutowareOutput:
    """Build the output as a PredictedObjects message (the node's ``output`` builder)."""

    def __init__(self) -> None:
        require()
        self.path_bound = sequence_bound(PredictedObjectKinematics, 'predicted_paths')
        self.pose_bound = sequence_bound(PredictedPath, 'path')
        self.truncated = 0  # outputs cut to the type's bounds, since start

    def agent(self, source, offsets: np.ndarray, probabilities: np.ndarray,
              covariances: Optional[np.ndarray], sources: Optional[np.ndarray] = None):
        """Build one PredictedObject from its input agent and the kept modes (offsets)."""
        path_bound, pose_bound = self.path_bound, self.pose_bound
        start = source.current_pose.position
        positions = np.asarray(offsets, dtype=np.float64) + (start.x, start.y)
        probabilities = np.asarray(probabilities, dtype=np.float64)
        if path_bound is not None and len(probabilities) > path_bound:
            self.truncated += 1  # the most probable paths, renormalised
            positions, probabilities = positions[:path_bound], probabilities[:path_bound]
            probabilities = probabilities / probabilities.sum()
            sources = None if sources is None else sources[:path_bound]
        if pose_bound is not None and positions.shape[1] > pose_bound:
            self.truncated += 1  # the horizon cut at the bound
            positions = positions[:, :pose_bound]
        obj = _object_of(source)
        num_steps = positions.shape[1]
        exact = sources is not None and getattr(source, 'orientations', None) is not None
        if not exact:
            headings = _travel_headings(positions, start)
        paths = []
        for mode in range(len(probabilities)):
            if exact:
                rows = int(sources[mode]) * source.num_steps + np.arange(num_steps)
                orientations = source.orientations[rows]
                heights = source.heights[rows]
            else:
                orientations = [(0.0, 0.0, math.sin(0.5 * h), math.cos(0.5 * h))
                                for h in headings[mode]]
                heights = [start.z] * num_steps
            path = PredictedPath(confidence=float(probabilities[mode]))
            path.time_step.sec, path.time_step.nanosec = (int(source.time_step.sec),
                                                          int(source.time_step.nanosec))
            path.path = [_pose(x, y, z, q) for (x, y), z, q in
                         zip(positions[mode], heights, orientations)]
            paths.append(path)
        obj.kinematics.predicted_paths = paths
        return obj

    @staticmethod
    def array(header, agents: list, selection: str):
        """Build the output message; ``selection`` has no field in PredictedObjects."""
        msg = PredictedObjects(objects=agents)
        msg.header.stamp.sec, msg.header.stamp.nanosec = (int(header.stamp.sec),
                                                          int(header.stamp.nanosec))
        msg.header.frame_id = header.frame_id
        return msg


def _object_of(source):
    """Return a PredictedObject with everything of the source but its paths."""
    obj = PredictedObject()
    original = getattr(source, 'source', None)
    if original is not None:  # came in as a PredictedObject: carried through unchanged
        obj.object_id = original.object_id
        obj.existence_probability = original.existence_probability
        obj.classification = list(original.classification)
        obj.shape = original.shape
        kinematics = original.kinematics
        obj.kinematics.initial_pose_with_covariance = kinematics.initial_pose_with_covariance
        obj.kinematics.initial_twist_with_covariance = kinematics.initial_twist_with_covariance
        obj.kinematics.initial_acceleration_with_covariance = (
            kinematics.initial_acceleration_with_covariance)
        return obj
    obj.object_id.uuid = list(agent_id_to_uuid_bytes(source.agent_id))
    obj.existence_probability = 1.0
    obj.classification = [ObjectClassification(
        label=AGENT_TYPE_TO_LABEL.get(int(source.agent_type), 0), probability=1.0)]
    p, q = source.current_pose.position, source.current_pose.orientation
    obj.kinematics.initial_pose_with_covariance.pose = _pose(p.x, p.y, p.z,
                                                             (q.x, q.y, q.z, q.w))
    return obj
