"""
Autoware's ``autoware_perception_msgs/PredictedObjects`` in and out of the pruner.

The package is Autoware's own, imported when it is installed (``available()``); this
project installs no copy of it. The node reads and writes the message as CDR bytes
(:mod:`wta_pruner.ros.predicted_objects_cdr`); this module holds what needs the
package: the classes, their bounds, and rclpy messages in and out for tools and tests.
What maps to what:

- object ``object_id`` (UUID) <-> ``agent_id``: the 16 bytes as 32 hex digits, and back;
  an ``agent_id`` that is not 32 lowercase hex digits becomes the first 16 bytes of its
  SHA-256 (one way). Two agents whose ids map to one UUID: the second is rejected
  (``duplicate_object_id``).
- ``classification`` <-> ``agent_type``: the most probable label; CAR, TRUCK, BUS,
  TRAILER, MOTORCYCLE -> VEHICLE, BICYCLE -> CYCLIST, PEDESTRIAN -> PEDESTRIAN, the
  rest -> UNKNOWN. Objects that came in as PredictedObjects keep their classification
  list, existence probability, shape and initial pose, twist and acceleration (with
  covariances) unchanged (their bytes); from a ForecastArray, VEHICLE -> CAR, CYCLIST
  -> BICYCLE, PEDESTRIAN -> PEDESTRIAN, UNKNOWN -> UNKNOWN with probability 1,
  existence 1, zero twist and acceleration, a default shape.
- ``predicted_paths`` <-> modes: path k's poses are mode k's steps, read as offsets
  from the initial pose in float64 (x, y; Autoware's paths usually start at the
  current pose), ``time_step`` the agent's, ``confidence`` <-> probability
  (renormalised over the kept paths on output). Every path of an object must have as
  many poses (else ``ragged_paths``) and the same time step (else
  ``inconsistent_time_steps``). An object with a non-finite value among those
  published as they came (pose z and orientations, twist, acceleration, covariances,
  shape, probabilities) is rejected (``non_finite_object``), and one whose
  ``existence_probability`` is not in [0, 1] (``invalid_existence_probability``):
  nothing non-finite or out of range is published. The per-message limits and the
  length and time-step checks act before any pose is read.
- Bounds: the released type bounds neither paths per object nor poses per path, so a
  K = 64 input comes in whole. Where an installed type does bound them (the older
  autoware_auto_perception_msgs had 10 paths of 100 poses), the output keeps the most
  probable paths up to the bound, renormalised, and cuts each path at the bound,
  counted in ``truncated``.
- Poses: a kept path that is an input path (greedy, NMS) is published with its input
  poses, bit for bit; a merged path is the initial pose's (x, y) plus its offsets in
  float64, its heading its own direction of travel, its z the initial pose's.
- Lost: PredictedPaths carry no covariances, so merged and kept covariances are not
  published; the output's ``selection`` text has no field (it is on ``/diagnostics``
  and in the node's log only).
"""

from typing import Optional

from wta_pruner.ros.predicted_objects_cdr import (AutowareOutput, decode_predicted_objects,
                                                  DecodedPredictedObjects)

try:
    from autoware_perception_msgs.msg import (PredictedObjectKinematics, PredictedObjects,
                                              PredictedPath)
except ImportError:  # not an Autoware machine: ForecastArray only
    PredictedObjectKinematics = PredictedObjects = PredictedPath = None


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


def output_builder() -> AutowareOutput:
    """Return the bytes output builder with the installed type's bounds."""
    require()
    return AutowareOutput(sequence_bound(PredictedObjectKinematics, 'predicted_paths'),
                          sequence_bound(PredictedPath, 'path'))


def read_message(msg, limits=None) -> DecodedPredictedObjects:
    """Read an rclpy PredictedObjects as the node reads its bytes (limits: see the decoder)."""
    from rclpy.serialization import serialize_message
    return decode_predicted_objects(serialize_message(msg), limits)


def to_message(output):
    """Return an encoded output (``AutowareOutput``'s) as an rclpy PredictedObjects."""
    from rclpy.serialization import deserialize_message
    require()
    return deserialize_message(output.data, PredictedObjects)
