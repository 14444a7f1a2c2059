"""
The wta_pruner node: 64-mode forecasts in, M-mode forecasts out, for planners.

Topics (relative to the node, default name ``wta_pruner``):

- ``~/input/forecasts`` (wta_pruner_msgs/ForecastArray): forecasts from upstream.
- ``~/output/forecasts`` (wta_pruner_msgs/ForecastArray): pruned forecasts, the input
  header unchanged so planners can measure latency against header.stamp.
- ``~/output/markers`` (visualization_msgs/MarkerArray): a line strip per kept mode,
  opacity by probability; built only when ``publish_markers`` is true and somebody
  subscribes.
- ``~/debug/processing_time_ms`` (std_msgs/Float64): received to published, per message
  (from the serialized message in, so deserialising counts).
- ``/diagnostics`` (diagnostic_msgs/DiagnosticArray): counts, budget fallbacks and
  overruns, processing-time percentiles.

QoS for forecasts in and out: reliable, volatile, keep-last. Out, depth ``qos_depth``
(1, as Autoware planners use); in, depth ``input_queue_depth`` (3): a 6.6 MB message
takes tens of milliseconds on the default transport, and two of them can land while
one is being pruned. Inputs lost before the node took them are not silent: a gap in
the publisher's sequence numbers is counted (``messages_skipped``) and logged, whether
the node's queue overwrote them or the publisher's history or the transport dropped
them (the gap does not say which). Counted while one publisher is matched; an RMW that
reports no sequence numbers counts nothing.
"""

from collections import Counter, deque
import gc
import sys
import time
import traceback

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
import numpy as np
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import ColorRGBA, Float64, Header
from visualization_msgs.msg import Marker, MarkerArray

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.budget import CostModel, requested_method
from wta_pruner.pruner.em_head import (describe_objective, describe_validation, load_head,
                                       validated_for, validation_mismatch)
from wta_pruner.pruner.head_features import compile_kernels as compile_head_kernels
from wta_pruner.pruner.merge_kernels import compile_kernels as compile_merge_kernels
from wta_pruner.pruner.pipeline import PruningConfig, Timing
from wta_pruner.pruner.validation import MAX_FRAME_ID_BYTES, REASON_TEXT, REJECTION_REASONS
from wta_pruner.ros.conversions import float32_values, forecast_positions
from wta_pruner.ros.forecast_cdr import decode_forecast_array, is_little_endian_cdr
from wta_pruner.ros.parameters import (check_value, CLASS_NAMES, descriptor, FORECAST_ARRAY,
                                       NODE_NAME, parameter_specs, PREDICTED_OBJECTS)
from wta_pruner.ros.pruning import CdrOutput, MessageOutput, observe_publish, prune_forecast_array
from wta_pruner_msgs.msg import ForecastArray

INPUT_TOPIC = '~/input/forecasts'
OUTPUT_TOPIC = '~/output/forecasts'
MARKER_TOPIC = '~/output/markers'
PROCESSING_TIME_TOPIC = '~/debug/processing_time_ms'
DEFAULT_INPUT_TOPIC = f'/{NODE_NAME}/input/forecasts'
DEFAULT_OUTPUT_TOPIC = f'/{NODE_NAME}/output/forecasts'
DEFAULT_PROCESSING_TIME_TOPIC = f'/{NODE_NAME}/debug/processing_time_ms'
WARNING_THROTTLE_S = 2.0
# What the pipeline did instead when a stage raised (PruneResult.errors), for the log.
ERROR_ANSWERS = {'rescore': 'own weights', 'select': 'greedy',
                 'calibrate': 'uncalibrated probabilities', 'output': 'the agent rejected'}
PERCENTILE_WINDOW = 1000  # messages behind the processing-time percentiles


class Interface:
    """A message type the node can take or publish, and its topics (Autoware's names)."""

    def __init__(self, name: str, message_class, input_topic: str, output_topic: str):
        self.name, self._message_class = name, message_class
        self.input_topic, self.output_topic = input_topic, output_topic

    def message_class(self):
        """Return the message class; RuntimeError when its package is not installed."""
        return self._message_class()


def _predicted_objects():
    from wta_pruner.ros import autoware
    autoware.require()
    return autoware.PredictedObjects


INTERFACES = {
    FORECAST_ARRAY: Interface(FORECAST_ARRAY, lambda: ForecastArray, INPUT_TOPIC, OUTPUT_TOPIC),
    PREDICTED_OBJECTS: Interface(PREDICTED_OBJECTS, _predicted_objects, '~/input/objects',
                                 '~/output/objects'),
}


def forecast_qos(depth: int) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: what planners subscribe with."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def check_frame_id(frame_id: str) -> None:
    """Raise ValueError when a header's frame_id is beyond MAX_FRAME_ID_BYTES."""
    if len(frame_id) > MAX_FRAME_ID_BYTES or len(frame_id.encode('utf-8', 'replace')) \
            > MAX_FRAME_ID_BYTES:
        raise ValueError(f'header.frame_id is {len(frame_id.encode("utf-8", "replace"))} '
                         f'bytes, more than {MAX_FRAME_ID_BYTES}')


class ConfigurationError(Exception):
    """A parameter value the node cannot start with; the message is one line."""


def load_em_head(path: str):
    """
    Load the EM head of ``em_head_path``; None for an empty path. HeadError if bad.

    numpy only (no torch) and bounded reads of about a megabyte at most, and its kernels
    were compiled when the node started: a swap takes milliseconds, the first included.
    """
    return load_head(path) if path else None


def _shown_id(agent_id: str, limit: int = 64) -> str:
    """Return an agent id as the log shows it: never empty, long ones cut."""
    if not agent_id:
        return '<empty id>'
    return agent_id if len(agent_id) <= limit else f'{agent_id[:limit]}... ({len(agent_id)} chars)'


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f'{type(error).__name__}: {text[0]}' if text else type(error).__name__


class PruningStats:
    """Counters and processing times since start, and since the last report."""

    def __init__(self) -> None:
        self.received = 0
        self.skipped = 0  # never taken: lost before the node (publisher sequence gaps)
        self.skipped_since_report = 0
        self.malformed = 0
        self.published = 0
        self.agents_in = 0
        self.agents_out = 0
        self.rejected = Counter()
        self.rejected_since_report = 0
        self.rescored = 0
        self.not_rescored = 0
        self.rescore_failed = 0
        self.rescore_failed_since_report = 0  # agents the head failed on: WARN
        self.below_floor = 0  # kept modes dropped by min_probability
        self.truncated = 0  # PredictedObjects cut to the type's bounds
        self.failed = 0  # messages an unexpected error kept from being answered
        self.exceptions = Counter()  # by type name, survived anywhere in the node
        self.exceptions_since_report = 0
        self.times_ms = []
        self.recent_ms = deque(maxlen=PERCENTILE_WINDOW)
        self.last_ms = float('nan')
        self.applied = Counter()
        self.fallbacks = 0
        self.merges_stopped = 0
        self.overruns = 0
        self.overruns_since_report = 0

    def record(self, result, elapsed_ms: float, budget_ms: float = 0.0) -> None:
        """Count one processed message; ``budget_ms`` > 0 counts it late past that."""
        self.published += 1
        self.applied.update(outcome.method for outcome in result.outcomes)
        self.fallbacks += result.fallback
        self.merges_stopped += result.stopped
        late = budget_ms > 0 and elapsed_ms > budget_ms
        self.overruns += late
        self.overruns_since_report += late
        self.recent_ms.append(elapsed_ms)
        self.agents_in += result.agents_in
        self.agents_out += result.agents_out
        self.rejected.update(reason for _, reason in result.rejections)
        self.rejected_since_report += len(result.rejections)
        self.rescored += result.rescored
        self.not_rescored += result.not_rescored
        self.rescore_failed += result.rescore_failed
        self.rescore_failed_since_report += result.rescore_failed
        self.below_floor += result.modes_below_floor
        self.times_ms.append(elapsed_ms)
        self.last_ms = elapsed_ms

    def report_values(self) -> list:
        """Return key-value pairs for diagnostics and clear the per-report window."""
        window = np.array(self.times_ms)
        recent = np.array(self.recent_ms)

        def summary(reduce):
            return f'{reduce(window):.3f}' if window.size else 'n/a'

        def percentile(q):
            return f'{np.percentile(recent, q):.3f}' if recent.size else 'n/a'
        values = {
            'messages_received': self.received,
            'messages_skipped': self.skipped,
            'messages_malformed': self.malformed,
            'messages_published': self.published,
            'messages_failed': self.failed,
            'agents_received': self.agents_in,
            'agents_published': self.agents_out,
            'agents_rejected': sum(self.rejected.values()),
            'agents_rescored': self.rescored,
            'agents_not_rescored_head_mismatch': self.not_rescored,
            'agents_not_rescored_head_failed': self.rescore_failed,
            'modes_below_probability_floor': self.below_floor,
            'outputs_cut_to_type_bounds': self.truncated,
            'exceptions': sum(self.exceptions.values()),
            'processing_time_ms_last': f'{self.last_ms:.3f}',
            'processing_time_ms_mean': summary(np.mean),
            'processing_time_ms_max': summary(np.max),
            'processing_window_messages': len(self.times_ms),
            'processing_time_ms_p50': percentile(50),
            'processing_time_ms_p90': percentile(90),
            'processing_time_ms_p99': percentile(99),
            'processing_time_ms_recent_max': percentile(100),
            'processing_recent_messages': len(self.recent_ms),
            'budget_fallbacks': self.fallbacks,
            'budget_merges_stopped': self.merges_stopped,
            'budget_overruns': self.overruns,
        }
        for method in registry.names():
            values[f'applied_{method}'] = self.applied.get(method, 0)
        for reason in REJECTION_REASONS:
            values[f'rejected_{reason}'] = self.rejected.get(reason, 0)
        for name, count in sorted(self.exceptions.items()):
            values[f'exceptions_{name}'] = count
        self.times_ms = []
        return [KeyValue(key=key, value=str(value)) for key, value in values.items()]


class PrunerNodeCore:
    """
    The pruner's node behaviour, shared by the plain and the managed (lifecycle) node.

    A subclass is also an rclpy Node: it calls :meth:`_init_core` once, then
    :meth:`_setup_parameters` (declare, check, configure; a ConfigurationError if a
    value cannot be used), :meth:`_create_outputs` and :meth:`_create_input`.
    """

    def _init_core(self, clock) -> None:
        # Here (from numba's cache: tens of ms), not in a message's latency or a head swap.
        compile_merge_kernels()
        compile_head_kernels()
        self._processing_clock = clock
        self._costs = CostModel()
        self._head = self._pending_head = None
        self._head_path = ''
        self._stats = PruningStats()
        self._traced = set()  # exception types whose traceback was logged
        self._head_mismatch = None  # how the head runs outside what it was validated for
        self._input = self._output = self._markers = None
        self._processing_time = self._diagnostics = self._timer = None
        self._parameter_callbacks_added = False

    def _setup_parameters(self) -> None:
        self._parameter_specs = {spec.name: spec for spec in parameter_specs()}
        for spec in self._parameter_specs.values():
            if self.has_parameter(spec.name):  # a managed node configured again
                continue
            try:
                self.declare_parameter(spec.name, spec.default, descriptor(spec))
            except ParameterException as error:
                raise ConfigurationError(
                    f'parameter {spec.name}: {error}'.splitlines()[0]) from None
        # Values from a params file or the command line skip the set callback: check them.
        self._head_path = ''
        verdict = self._check_parameters([self.get_parameter(name)
                                          for name in self._parameter_specs])
        if not verdict.successful:
            raise ConfigurationError(verdict.reason)
        self._head = None
        self._configure()
        if not self._parameter_callbacks_added:
            self.add_on_set_parameters_callback(self._check_parameters)
            self.add_post_set_parameters_callback(self._apply_parameters)
            self._parameter_callbacks_added = True

    def _create_outputs(self, create_publisher) -> None:
        """Create the output publishers with ``create_publisher`` (plain or lifecycle)."""
        depth = self.get_parameter('qos_depth').value
        interface = INTERFACES[self.get_parameter('output_type').value]
        self._output_builder = self._builder()
        self._output = create_publisher(interface.message_class(), interface.output_topic,
                                        forecast_qos(depth))
        self._markers = create_publisher(MarkerArray, MARKER_TOPIC, forecast_qos(depth))
        self._processing_time = create_publisher(Float64, PROCESSING_TIME_TOPIC, 10)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._timer = self.create_timer(self.get_parameter('diagnostics_period_s').value,
                                        self._publish_diagnostics)

    def _create_input(self) -> None:
        interface = INTERFACES[self.get_parameter('input_type').value]
        self._input_class = interface.message_class()
        # Raw: the message is timed from its bytes, deserialising included.
        self._last_sequence = None
        self._input = self.create_subscription(
            self._input_class, interface.input_topic, self._on_input,
            forecast_qos(self.get_parameter('input_queue_depth').value), raw=True)

    def _destroy_input(self) -> None:
        if self._input is not None:
            self.destroy_subscription(self._input)
            self._input = None

    def _destroy_outputs(self) -> None:
        for publisher in (self._output, self._markers, self._processing_time,
                          self._diagnostics):
            if publisher is not None:
                self.destroy_publisher(publisher)
        if self._timer is not None:
            self.destroy_timer(self._timer)
        self._output = self._markers = self._processing_time = None
        self._diagnostics = self._timer = None

    def _builder(self):
        """Return the output builder for the output type (and the input's encoding)."""
        if self.get_parameter('output_type').value == PREDICTED_OBJECTS:
            from wta_pruner.ros.autoware import AutowareOutput
            return AutowareOutput()
        return None  # ForecastArray: CDR bytes or messages, chosen per message

    def _describe(self) -> str:
        return (f'pruning {self._input.topic_name if self._input else "(no input)"} -> '
                f'{self._output.topic_name} with {self._config}')

    @property
    def config(self) -> PruningConfig:
        """Return the selection settings the next message will use."""
        return self._config

    def message_counts(self) -> dict:
        """Return the input messages received, lost before the node, malformed; published."""
        stats = self._stats
        return {'received': stats.received, 'skipped': stats.skipped,
                'malformed': stats.malformed, 'published': stats.published}

    def budget_summary(self) -> dict:
        """Return the methods applied and the budget's fallbacks and overruns so far."""
        stats = self._stats
        return {'applied': dict(stats.applied), 'fallbacks': stats.fallbacks,
                'merges_stopped': stats.merges_stopped, 'overruns': stats.overruns}

    def record_error(self, where: str, error: BaseException) -> None:
        """Count an error the node survived by type, and log it (traceback once per type)."""
        name = type(error).__name__
        self._stats.exceptions[name] += 1
        self._stats.exceptions_since_report += 1
        if name not in self._traced:
            self._traced.add(name)
            self.get_logger().error(
                f'{where}: survived {_first_line(error)}\n'
                + ''.join(traceback.format_exception(type(error), error, error.__traceback__)))
        else:
            self.get_logger().error(f'{where}: survived {_first_line(error)} '
                                    f'({self._stats.exceptions[name]} so far)',
                                    throttle_duration_sec=WARNING_THROTTLE_S)

    def _check_parameters(self, parameters) -> SetParametersResult:
        try:
            return self._verdict(parameters)
        except Exception as error:  # an answer, never a dead parameter service
            self.record_error('parameter check', error)
            return SetParametersResult(successful=False,
                                       reason=f'could not check: {_first_line(error)}')

    def _verdict(self, parameters) -> SetParametersResult:
        # A new em_head_path is loaded here, so a bad file is refused with its reason.
        self._pending_head = self._head
        for parameter in parameters:
            spec = self._parameter_specs.get(parameter.name)
            problem = None if spec is None else check_value(spec, parameter.value)
            if problem:
                return SetParametersResult(successful=False, reason=problem)
            if parameter.name in ('input_type', 'output_type'):
                try:
                    INTERFACES[parameter.value].message_class()
                except RuntimeError as error:
                    return SetParametersResult(successful=False,
                                               reason=f'{parameter.name}: {error}')
            if parameter.name == 'em_head_path' and parameter.value != self._head_path:
                try:
                    self._pending_head = load_em_head(parameter.value)
                except ValueError as error:  # HeadError: missing, corrupt or tampered
                    return SetParametersResult(successful=False, reason=str(error))
                except Exception as error:  # numpy or the OS: refused all the same
                    return SetParametersResult(
                        successful=False,
                        reason=f'{parameter.value}: cannot load ({_first_line(error)})')
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        try:
            self._configure()
        except Exception as error:  # keeps the previous configuration
            self.record_error('parameter update', error)

    def _configure(self) -> None:
        value = {name: self.get_parameter(name).value for name in self._parameter_specs}
        self._config = PruningConfig(
            selection=value['selection'], num_modes=value['num_modes'],
            nms_distance_m=value['nms_distance_m'],
            merge_max_iterations=value['merge_max_iterations'], strict=value['strict'],
            latency_budget_ms=value['latency_budget_ms'], max_agents=value['max_agents'],
            max_input_modes=value['max_input_modes'], max_mode_steps=value['max_mode_steps'],
            class_nms_distance_m=tuple(value[f'nms_distance_{name}_m'] for name in CLASS_NAMES),
            min_probability=value['min_probability'])
        self._publish_markers = value['publish_markers']
        if value['em_head_path'] != self._head_path:
            self._head, self._head_path = self._pending_head, value['em_head_path']
        self._check_head_validation()

    def _check_head_validation(self) -> None:
        """Note (and log once) when the head runs with a selection it was not fitted for."""
        try:
            self._note_head_mismatch()
        except Exception as error:  # the note must not cost the configuration
            self.record_error('EM head validation check', error)

    def _note_head_mismatch(self) -> None:
        mismatch = None
        if self._head is not None:
            method = registry.get(requested_method(self._config.selection))
            distance = self._config.nms_distances(())
            mismatch = validation_mismatch(
                self._head.config, method.name, self._config.num_modes,
                distance if np.isscalar(distance) else None,
                method.seeded or method.name == registry.NMS)
        if mismatch and mismatch != self._head_mismatch:
            self.get_logger().warning(f'the EM head runs outside what it was validated for: '
                                      f'{mismatch}')
        self._head_mismatch = mismatch

    def _on_input(self, data: bytes, info: dict) -> None:
        try:
            self._count_skipped(info.get('publication_sequence_number'))
        except Exception as error:
            self.record_error('input sequence check', error)
        self.process_serialized(data)

    def _count_skipped(self, sequence) -> None:
        """Count the inputs a gap in the publisher's sequence numbers says were never taken."""
        # Sequence numbers are per publisher and the info does not say whose: count gaps
        # only while there is one, and forget the last number whenever there is not (the
        # next one may be another publisher's). A lower number is a new publisher.
        if self._input.get_publisher_count() != 1:
            self._last_sequence = None
            return
        previous, self._last_sequence = self._last_sequence, sequence
        if sequence is None or previous is None or sequence <= previous + 1:
            return
        missed = sequence - previous - 1
        self._stats.skipped += missed
        self._stats.skipped_since_report += missed
        self.get_logger().warning(
            f'{missed} input message(s) lost before the node took them ({self._stats.skipped} '
            'so far): overwritten in the input queue (input_queue_depth '
            f'{self.get_parameter("input_queue_depth").value}) or dropped on the way, '
            "from the publisher's history or the transport",
            throttle_duration_sec=WARNING_THROTTLE_S)

    def process_serialized(self, data: bytes) -> float:
        """
        Prune one serialized ForecastArray and publish; return the processing time, ms.

        Never raises: an error that the pruning's own fallbacks did not absorb is
        counted (``messages_failed``, ``exceptions_<type>``) and logged; NaN is returned.
        """
        try:
            # Huge but valid values overflow float32 on the way; the results are checked
            # for finiteness (and recomputed or dropped), so numpy's warnings are noise.
            with np.errstate(over='ignore', invalid='ignore', divide='ignore'):
                return self._process_serialized(data)
        except Exception as error:
            self._stats.failed += 1
            self.record_error('forecast callback', error)
            return float('nan')

    def _process_serialized(self, data: bytes) -> float:
        started = self._processing_clock()
        self._stats.received += 1
        # Little-endian CDR (what rmw_fastrtps writes) is read into numpy views and the
        # output written back as bytes: rclpy's conversion of every field to and from
        # Python objects cost more than the pruning. Anything else goes through rclpy.
        # PredictedObjects always go through rclpy (and are read per pose).
        native = self._input_class is ForecastArray
        fast = native and is_little_endian_cdr(data)
        try:
            msg = decode_forecast_array(data) if fast else deserialize_message(
                data, self._input_class)
            if not native:
                from wta_pruner.ros.autoware import decode_predicted_objects
                msg = decode_predicted_objects(msg)
            check_frame_id(msg.header.frame_id)
        except Exception as error:  # CdrError, or rclpy's plain exceptions on bad CDR
            self._stats.malformed += 1
            self.get_logger().warning(
                f'dropped a message that is not a {self._input_class.__name__} '
                f'({len(data)} bytes: '
                f'{str(error).splitlines()[0] if str(error) else type(error).__name__})',
                throttle_duration_sec=WARNING_THROTTLE_S)
            return float('nan')
        config = self._config
        budget_s = config.latency_budget_ms / 1000.0
        timing = Timing(self._processing_clock, self._costs,
                        started + budget_s if budget_s > 0 else None)
        output = self._output_builder or (CdrOutput if fast else MessageOutput)
        result = prune_forecast_array(msg, config, self._head, timing, output)
        publishing = self._processing_clock()
        self._output.publish(result.output.data if output is CdrOutput else result.output)
        finished = self._processing_clock()
        observe_publish(timing, result, finished - publishing)
        for stage, error in result.errors:
            answer = ERROR_ANSWERS.get(stage, 'greedy')
            self.record_error(f'{stage} (answered with {answer})', error)
        elapsed_ms = 1000.0 * (finished - started)
        self._stats.record(result, elapsed_ms, config.latency_budget_ms)
        self._stats.truncated = getattr(self._output_builder, 'truncated', 0)
        self._processing_time.publish(Float64(data=elapsed_ms))
        if result.rejections:
            listed = ', '.join(f'{_shown_id(agent_id)} ({REASON_TEXT[reason]})'
                               for agent_id, reason in result.rejections[:5])
            more = len(result.rejections) - 5
            self.get_logger().warning(
                f'dropped {len(result.rejections)} of {result.agents_in} agents: {listed}'
                + (f' and {more} more' if more > 0 else ''),
                throttle_duration_sec=WARNING_THROTTLE_S)
        if (self._publish_markers and self._output_builder is None
                and self._markers.get_subscription_count() > 0):
            self._markers.publish(forecast_markers(result.output))
        return elapsed_ms

    def _publish_diagnostics(self) -> None:
        try:
            self._report()
        except Exception as error:
            self.record_error('diagnostics', error)

    def _head_values(self, mismatch) -> list:
        if self._head is None:
            return []
        record = validated_for(self._head.config)
        text = ('nothing' if record is None else
                f'{", ".join(record.get("methods", ()))}; M={record.get("num_modes")}; '
                f'{record.get("nms_distance_m")} m')
        return [KeyValue(key='em_head_validated_for', value=text),
                KeyValue(key='em_head_mismatch', value=mismatch or ''),
                KeyValue(key='em_head_objective',
                         value=describe_objective(self._head.config.training)),
                KeyValue(key='em_head_validation', value=describe_validation(
                    self._head.config))]

    def _report(self) -> None:
        status = DiagnosticStatus(name=f'{self.get_name()}: forecast pruning',
                                  hardware_id=self.get_fully_qualified_name())
        rejected = self._stats.rejected_since_report
        late = self._stats.overruns_since_report
        skipped = self._stats.skipped_since_report
        errors = self._stats.exceptions_since_report
        not_rescored = self._stats.rescore_failed_since_report
        mismatch = self._head_mismatch
        status.level = (DiagnosticStatus.WARN if rejected or late or skipped or errors
                        or not_rescored or mismatch else DiagnosticStatus.OK)
        problems = [f'{errors} errors survived'] if errors else []
        problems += ([f'{not_rescored} agents not rescored (the EM head failed)']
                     if not_rescored else [])
        problems += [f'{rejected} agents rejected'] if rejected else []
        problems += [f'{late} messages over the latency budget'] if late else []
        problems += [f'{skipped} input messages skipped'] if skipped else []
        status.message = (', '.join(problems) + ' since last report' if problems
                          else f'{self._config.selection}, {self._config.num_modes} modes')
        if mismatch:
            status.message += f'; EM head not validated for this selection: {mismatch}'
        self._stats.rejected_since_report = self._stats.overruns_since_report = 0
        self._stats.skipped_since_report = self._stats.exceptions_since_report = 0
        self._stats.rescore_failed_since_report = 0
        status.values = self._stats.report_values() + self._head_values(mismatch)
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(array)


class WtaPrunerNode(PrunerNodeCore, Node):
    """
    Subscribes to 64-mode forecasts, prunes each agent to M modes, republishes.

    ``clock`` (seconds) times every message and its budget; tests inject one.
    """

    def __init__(self, clock=time.perf_counter, **kwargs) -> None:
        Node.__init__(self, NODE_NAME, **kwargs)
        self._init_core(clock)
        self._setup_parameters()
        self._create_outputs(self.create_publisher)
        self._create_input()
        self.get_logger().info(self._describe())


def forecast_markers(msg, line_width_m: float = 0.15) -> MarkerArray:
    """
    Draw a DELETEALL, then a line strip per kept mode, opacity by probability.

    ``msg`` is a ForecastArray or an :class:`~wta_pruner.ros.forecast_cdr.EncodedForecastArray`.
    """
    header = msg.header
    if not isinstance(header, Header):
        header = Header(stamp=Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec),
                        frame_id=header.frame_id)
    markers = [Marker(header=header, action=Marker.DELETEALL)]
    for agent in msg.agents:
        positions = forecast_positions(agent)
        probabilities = float32_values(agent.probabilities)
        top = float(probabilities.max()) if probabilities.size else 1.0
        start = Point(x=agent.current_pose.position.x, y=agent.current_pose.position.y)
        for mode, (path, probability) in enumerate(
                zip(positions.tolist(), probabilities.tolist())):
            shade = probability / top if top > 0 else 1.0
            marker = Marker(header=header, ns=agent.agent_id, id=mode,
                            type=Marker.LINE_STRIP, action=Marker.ADD)
            marker.pose.orientation.w = 1.0
            marker.scale.x = line_width_m
            marker.color = ColorRGBA(r=1.0, g=0.6 * (1.0 - shade), b=0.1,
                                     a=0.25 + 0.75 * shade)
            marker.points = [start] + [Point(x=x, y=y) for x, y in path]
            markers.append(marker)
    return MarkerArray(markers=markers)


def spin_until_shutdown(node: Node, period_s: float = 0.1) -> None:
    """
    Spin ``node`` until the context shuts down (SIGINT, SIGTERM, rclpy.shutdown).

    A plain ``rclpy.spin`` can block for good when the signal arrives while the node is
    still starting up (seen with a model being loaded): polling ``rclpy.ok`` between
    short waits ends the process within ``period_s`` either way.

    An exception out of a callback that the node did not catch itself (rclpy's own
    service callbacks raise some: a lifecycle transition id that does not exist in the
    current state) is counted and logged, and spinning goes on.
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok():
            try:
                executor.spin_once(timeout_sec=period_s)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except Exception as error:
                if isinstance(node, PrunerNodeCore):
                    node.record_error('callback', error)
                else:
                    node.get_logger().error(f'survived {_first_line(error)}')
    finally:
        executor.shutdown()


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 256 << 20) -> bool:
    """
    Make glibc keep freed memory for reuse instead of returning it to the kernel.

    Every message allocates and frees arrays of up to megabytes. With glibc's defaults
    many of them are fresh mmaps that page-fault on first touch: measured here, that
    was about a third of the node's time on a 6.6 MB message. This raises the mmap and
    trim thresholds for the whole process (so also for rclpy's buffers); the price is
    resident memory kept at its high-water mark. Return false where it cannot be done.
    """
    import ctypes
    import ctypes.util
    mallopt_trim_threshold, mallopt_mmap_threshold = -1, -3  # M_TRIM_THRESHOLD, M_MMAP_...
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        return bool(libc.mallopt(mallopt_mmap_threshold, mmap_threshold)
                    and libc.mallopt(mallopt_trim_threshold, trim_threshold))
    except (OSError, AttributeError):  # not glibc
        return False


def run_node(make_node, program: str, args=None) -> int:
    """
    Init rclpy, build the node with ``make_node()``, spin it until shutdown, clean up.

    A :class:`ConfigurationError` while building becomes a one-line error and exit
    status 1; SIGINT and SIGTERM end the process with status 0.
    """
    exit_code = 0
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        # Everything built so far (rclpy, numpy, numba and its kernels: over 100k objects)
        # lives as long as the process: out of the collector's sight, a full collection
        # no longer costs tens of milliseconds in the middle of a message.
        gc.freeze()
        spin_until_shutdown(node)
    except ConfigurationError as error:
        print(f'{program}: error: {error}', file=sys.stderr)
        exit_code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return exit_code


def prepare_process() -> None:
    """
    Set up the node's process: allocator thresholds.

    numpy's BLAS was loaded with this module and keeps its own thread count (the cores):
    the head's one matrix product takes 0.1 ms on two threads here, 0.19 ms on one.
    """
    keep_freed_memory()


def main(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner wta_pruner_node``."""
    prepare_process()
    return run_node(WtaPrunerNode, 'wta_pruner_node', args)


if __name__ == '__main__':
    sys.exit(main())
