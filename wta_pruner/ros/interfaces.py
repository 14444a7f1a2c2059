"""
The message types the node takes and publishes, each a registry entry with its topics.

An :class:`Interface` knows its message class, its topics, how to read its serialized
bytes into what :func:`~wta_pruner.ros.pruning.prune_forecast_array` takes, how to
build its output as bytes, and how to draw that output as markers; the node asks the
registry (:data:`INTERFACES`) by ``input_type`` and ``output_type`` and never branches
on the type. Both are read from plain CDR of either byte order and written to
little-endian CDR without a Python object per pose; input never goes through rclpy,
and another encapsulation is refused by name
(:class:`~wta_pruner.ros.forecast_cdr.UnsupportedEncapsulation`).

:func:`forecast_qos` is the one QoS of forecast topics, in and out, here and in the
tools: reliable, volatile, keep-last, as planners subscribe.
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from wta_pruner.ros import markers
from wta_pruner.ros.forecast_cdr import decode_forecast_array
from wta_pruner.ros.parameters import FORECAST_ARRAY, NODE_NAME, PREDICTED_OBJECTS
from wta_pruner.ros.pruning import CdrOutput
from wta_pruner_msgs.msg import ForecastArray

MARKER_TOPIC = '~/output/markers'
PROCESSING_TIME_TOPIC = '~/debug/processing_time_ms'
DEFAULT_INPUT_TOPIC = f'/{NODE_NAME}/input/forecasts'
DEFAULT_OUTPUT_TOPIC = f'/{NODE_NAME}/output/forecasts'
DEFAULT_OBJECTS_INPUT_TOPIC = f'/{NODE_NAME}/input/objects'
DEFAULT_OBJECTS_OUTPUT_TOPIC = f'/{NODE_NAME}/output/objects'
DEFAULT_PROCESSING_TIME_TOPIC = f'/{NODE_NAME}/debug/processing_time_ms'


def forecast_qos(depth: int) -> QoSProfile:
    """Return reliable, volatile, keep-last ``depth``: what planners subscribe with."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class Interface:
    """One message type of the node's input or output, and its relative topics."""

    name = ''
    input_topic = ''
    output_topic = ''

    def message_class(self):
        """Return the message class; RuntimeError when its package is not installed."""
        raise NotImplementedError

    def compile_kernels(self) -> None:
        """Compile (or load from numba's cache) what reading and writing it runs."""

    def decode(self, data: bytes, limits):
        """Read serialized bytes for the pruning adapter; ValueError when malformed."""
        raise NotImplementedError

    def output_builder(self):
        """Return the builder of :func:`~wta_pruner.ros.pruning.prune_forecast_array`."""
        raise NotImplementedError

    def draw(self, output) -> bytes:
        """Return the serialized MarkerArray of an output built by :meth:`output_builder`."""
        raise NotImplementedError


class ForecastArrayInterface(Interface):
    """wta_pruner_msgs/ForecastArray on ~/input/forecasts and ~/output/forecasts."""

    name = FORECAST_ARRAY
    input_topic = '~/input/forecasts'
    output_topic = '~/output/forecasts'

    def message_class(self):
        """Return ForecastArray."""
        return ForecastArray

    def decode(self, data: bytes, limits):
        """Read the bytes into numpy arrays (CdrError); plain CDR, either byte order."""
        return decode_forecast_array(data)

    def output_builder(self):
        """Return the CDR builder: arrays written straight to bytes."""
        return CdrOutput

    def draw(self, output) -> bytes:
        """Return a line strip per kept mode."""
        return markers.forecast_markers(output)


class PredictedObjectsInterface(Interface):
    """autoware_perception_msgs/PredictedObjects on ~/input/objects and ~/output/objects."""

    name = PREDICTED_OBJECTS
    input_topic = '~/input/objects'
    output_topic = '~/output/objects'

    def message_class(self):
        """Return PredictedObjects; RuntimeError with what to install when it is missing."""
        from wta_pruner.ros import autoware
        autoware.require()
        return autoware.PredictedObjects

    def compile_kernels(self) -> None:
        """Compile the scan, gather and writer kernels (merging's are the node's choice)."""
        from wta_pruner.ros import predicted_objects_cdr
        predicted_objects_cdr.compile_kernels()

    def decode(self, data: bytes, limits):
        """Read the bytes, the per-message limits applied before any pose is read."""
        from wta_pruner.ros.predicted_objects_cdr import decode_predicted_objects
        return decode_predicted_objects(data, limits)

    def output_builder(self):
        """Return the bytes builder with the installed type's bounds."""
        from wta_pruner.ros import autoware
        return autoware.output_builder()

    def draw(self, output) -> bytes:
        """Return a line strip per published path, through its poses."""
        return markers.predicted_objects_markers(output)


INTERFACES = {interface.name: interface
              for interface in (ForecastArrayInterface(), PredictedObjectsInterface())}
