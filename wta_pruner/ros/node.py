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
reports no sequence numbers counts nothing. A publisher whose QoS does not match the
input's (best effort, say) delivers nothing: the middleware's incompatible-QoS event
is counted (``input_qos_incompatible``) and logged, and ``/diagnostics`` stays at WARN
while a publisher of the input topic is left unmatched after such an event.

The node is put together from named parts: the parameter table
(:mod:`~wta_pruner.ros.parameters`), the message types it reads and writes
(:mod:`~wta_pruner.ros.interfaces`, no type branches here), the pruning adapter
(:mod:`~wta_pruner.ros.pruning`), the diagnostics (:mod:`~wta_pruner.ros.diagnostics`),
the markers (:mod:`~wta_pruner.ros.markers`) and the process loop
(:mod:`~wta_pruner.ros.process`); :class:`PrunerNodeCore` wires them into an rclpy node,
plain here or managed (:mod:`~wta_pruner.ros.lifecycle_node`).
"""

import sys
import threading
import time
import traceback

from diagnostic_msgs.msg import DiagnosticArray, KeyValue
import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import qos_policy_name_from_kind
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.budget import CostModel, requested_method
from wta_pruner.pruner.em_head import (describe_objective, describe_validation, load_head,
                                       rescoring_kernels, rescoring_kernels_loaded,
                                       validated_for, validation_mismatch)
from wta_pruner.pruner.errors import one_line
from wta_pruner.pruner.pipeline import PruningConfig, Timing
from wta_pruner.pruner.selection import merge_passes, NUMPY_KERNELS, resolve_merge_kernels
from wta_pruner.pruner.validation import (MAX_FRAME_ID_BYTES, REASON_TEXT,
                                          UNSUPPORTED_ENCAPSULATION)
from wta_pruner.ros.diagnostics import pruning_status, PruningStats, UNMANAGED
from wta_pruner.ros.forecast_cdr import UnsupportedEncapsulation
from wta_pruner.ros.interfaces import forecast_qos, INTERFACES, MARKER_TOPIC, PROCESSING_TIME_TOPIC
from wta_pruner.ros.parameters import (check_value, CLASS_NAMES, ConfigurationError, descriptor,
                                       NODE_NAME, parameter_specs)
from wta_pruner.ros.process import prepare_process, run_node
from wta_pruner.ros.pruning import observe_publish, prune_forecast_array

WARNING_THROTTLE_S = 2.0
# What the pipeline did instead when a stage raised (PruneResult.errors), for the log.
ERROR_ANSWERS = {'rescore': 'own weights', 'select': 'greedy',
                 'calibrate': 'uncalibrated probabilities', 'output': 'the agent rejected'}


class FrameIdError(ValueError):
    """A header.frame_id beyond MAX_FRAME_ID_BYTES (``reason``: what /diagnostics names)."""

    reason = 'frame_id_too_long'


def check_frame_id(frame_id: str) -> None:
    """Raise FrameIdError when a header's frame_id is beyond MAX_FRAME_ID_BYTES."""
    if len(frame_id) > MAX_FRAME_ID_BYTES or len(frame_id.encode('utf-8', 'replace')) \
            > MAX_FRAME_ID_BYTES:
        raise FrameIdError(f'header.frame_id is {len(frame_id.encode("utf-8", "replace"))} '
                           f'bytes, more than {MAX_FRAME_ID_BYTES}')


def load_em_head(path: str):
    """
    Load the EM head of ``em_head_path``; None for an empty path. HeadError if bad.

    numpy only (no torch, no numba) and bounded reads of about a megabyte at most: a
    check takes milliseconds.
    """
    return load_head(path) if path else None


class HeadSlot:
    """
    The EM head the node runs, the one a parameter check loaded, and one waiting to run.

    rclpy checks a change (:meth:`check`: a bad file is refused with its reason) before
    it applies it (:meth:`apply`): the head is loaded once, in the check. Rescoring needs
    numba's kernels, which a node without a head never loads (some 110 MB resident). So the
    first head of a node started without one waits while another thread loads them (some
    0.4 s), and the node goes on pruning with what it ran before: :meth:`current` serves
    the new head from the first message after they are loaded. At start (``wait``) they
    load before the node subscribes.
    """

    def __init__(self) -> None:
        self.path, self.head = '', None
        self._checked = None  # (path, head) loaded by the last check
        self._waiting = None  # (path, head) to serve once the kernels are loaded
        self._loader = None
        self.loader_error = None  # why the kernels could not be loaded, if they could not
        self._reported_error = None

    def check(self, path: str) -> None:
        """Load the head of ``path`` unless it runs already; HeadError if it is bad."""
        if path != self.path:
            self._checked = (path, load_em_head(path))

    def apply(self, path: str, wait: bool = False) -> None:
        """Serve the head of ``path`` (the one its check loaded), now or once it can run."""
        if path == self.path:
            self._waiting = None  # back to the head that runs: nothing to wait for
            return
        if self._waiting is not None and path == self._waiting[0] and not wait:
            return  # another parameter changed: the head that waits, as it was checked
        checked, self._checked = self._checked, None
        head = checked[1] if checked and checked[0] == path else load_em_head(path)
        if head is None or wait or rescoring_kernels_loaded():
            if head is not None:
                rescoring_kernels()
            self.path, self.head, self._waiting = path, head, None
            return
        self._waiting = (path, head)
        if self._loader is None or not self._loader.is_alive():
            self.loader_error = None  # a new attempt
            self._loader = threading.Thread(target=self._load_kernels, daemon=True,
                                            name='wta_pruner_kernels')
            self._loader.start()

    def _load_kernels(self) -> None:
        try:
            rescoring_kernels()
            self.loader_error = None
        except Exception as error:  # reported by the node; the head keeps waiting
            self.loader_error = error

    def new_loader_error(self):
        """Return the loader's error the first time it is asked for, else None."""
        error = self.loader_error
        if error is None or error is self._reported_error:
            return None
        self._reported_error = error
        return error

    @property
    def waiting_path(self) -> str:
        """Return the path of the head waiting for its kernels, or ''."""
        return self._waiting[0] if self._waiting is not None else ''

    def current(self) -> tuple:
        """Return (the head to rescore the next message with, whether it just started)."""
        waiting = self._waiting
        if waiting is not None and rescoring_kernels_loaded():
            (self.path, self.head), self._waiting = waiting, None
            return self.head, True
        return self.head, False

    def clear(self) -> None:
        """Run no head (a managed node cleaned up)."""
        self.path, self.head, self._checked, self._waiting = '', None, None, None


def _shown_id(agent_id: str, limit: int = 64) -> str:
    """Return an agent id as the log shows it: never empty, long ones cut."""
    if not agent_id:
        return '<empty id>'
    return agent_id if len(agent_id) <= limit else f'{agent_id[:limit]}... ({len(agent_id)} chars)'


class PrunerNodeCore:
    """
    The pruner's node behaviour, shared by the plain and the managed (lifecycle) node.

    A subclass is also an rclpy Node: it calls :meth:`_init_core` once, then
    :meth:`_setup_parameters` (declare, check, configure; a ConfigurationError if a
    value cannot be used), :meth:`_create_outputs` and :meth:`_create_input`.
    """

    def _init_core(self, clock) -> None:
        self._processing_clock = clock
        self._costs = CostModel()
        self._heads = HeadSlot()
        self._stats = PruningStats()
        self._traced = set()  # exception types whose traceback was logged
        self._head_mismatch = None  # how the head runs outside what it was validated for
        self._input = self._output = self._markers = None
        self._processing_time = self._diagnostics = self._timer = None
        self._parameter_callbacks_added = False
        self._merge_kernels = NUMPY_KERNELS  # resolved from the parameter at start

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
        self._heads.clear()
        verdict = self._check_parameters([self.get_parameter(name)
                                          for name in self._parameter_specs])
        if not verdict.successful:
            raise ConfigurationError(verdict.reason)
        self._configure(starting=True)
        if not self._parameter_callbacks_added:
            self.add_on_set_parameters_callback(self._check_parameters)
            self.add_post_set_parameters_callback(self._apply_parameters)
            self._parameter_callbacks_added = True

    def _create_outputs(self, create_publisher) -> None:
        """Create the output publishers with ``create_publisher`` (plain or lifecycle)."""
        depth = self.get_parameter('qos_depth').value
        self._output_interface = INTERFACES[self.get_parameter('output_type').value]
        self._output_interface.compile_kernels()  # here, not in the first message
        self._output_builder = self._output_interface.output_builder()
        self._output = create_publisher(self._output_interface.message_class(),
                                        self._output_interface.output_topic,
                                        forecast_qos(depth))
        self._markers = create_publisher(MarkerArray, MARKER_TOPIC, forecast_qos(depth))
        self._processing_time = create_publisher(Float64, PROCESSING_TIME_TOPIC, 10)
        self._diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._timer = self.create_timer(self.get_parameter('diagnostics_period_s').value,
                                        self._publish_diagnostics)

    def _create_input(self) -> None:
        self._input_interface = INTERFACES[self.get_parameter('input_type').value]
        self._input_interface.compile_kernels()  # here, not in the first message
        # Raw: the message is timed from its bytes, deserialising included.
        self._last_sequence = None
        self._input = self.create_subscription(
            self._input_interface.message_class(), self._input_interface.input_topic,
            self._on_input, forecast_qos(self.get_parameter('input_queue_depth').value),
            raw=True, event_callbacks=SubscriptionEventCallbacks(
                incompatible_qos=self._on_incompatible_qos))

    def _on_incompatible_qos(self, info) -> None:
        try:
            found = max(int(info.total_count_change), 1)
            self._stats.qos_incompatible += found
            self._stats.qos_incompatible_since_report += found
            self.get_logger().warning(
                f'{found} publisher(s) of {self._input.topic_name} offer QoS this input cannot '
                f'match ({qos_policy_name_from_kind(info.last_policy_kind)}; the input is '
                'reliable, volatile): nothing they publish arrives '
                f'({self._stats.qos_incompatible} so far)')
        except Exception as error:
            self.record_error('input QoS event', error)

    def _unmatched_input_publishers(self) -> int:
        """Count publishers of the input topic that the input has not matched."""
        if self._input is None:
            return 0
        return max(self.count_publishers(self._input.topic_name)
                   - self._input.get_publisher_count(), 0)

    def _destroy_input(self) -> None:
        if self._input is not None:
            self.destroy_subscription(self._input)
            self._input = None

    def _destroy_outputs(self, destroy_publisher) -> None:
        """Destroy the publishers with ``destroy_publisher`` (plain or lifecycle) and timer."""
        for publisher in (self._output, self._markers, self._processing_time,
                          self._diagnostics):
            if publisher is not None:
                destroy_publisher(publisher)
        if self._timer is not None:
            self.destroy_timer(self._timer)
        self._output = self._markers = self._processing_time = None
        self._diagnostics = self._timer = None

    def _describe(self) -> str:
        return (f'pruning {self._input.topic_name if self._input else "(no input)"} -> '
                f'{self._output.topic_name} with {self._config}')

    @property
    def _head(self):
        """Return the EM head the next message is rescored with, or None."""
        return self._serving_head()

    def _serving_head(self):
        """Return the head that runs; a waiting head whose kernels loaded starts here."""
        head, started = self._heads.current()
        if started:  # a head that waited for its kernels runs from this message on
            self.get_logger().info(f'EM head {self._heads.path} loaded: rescoring')
            self._check_head_validation()
        return head

    @property
    def _head_path(self) -> str:
        return self._heads.path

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
                f'{where}: survived {one_line(error)}\n'
                + ''.join(traceback.format_exception(type(error), error, error.__traceback__)))
        else:
            self.get_logger().error(f'{where}: survived {one_line(error)} '
                                    f'({self._stats.exceptions[name]} so far)',
                                    throttle_duration_sec=WARNING_THROTTLE_S)

    def _check_parameters(self, parameters) -> SetParametersResult:
        try:
            return self._verdict(parameters)
        except Exception as error:  # an answer, never a dead parameter service
            self.record_error('parameter check', error)
            return SetParametersResult(successful=False,
                                       reason=f'could not check: {one_line(error)}')

    def _verdict(self, parameters) -> SetParametersResult:
        # A new em_head_path is loaded here, so a bad file is refused with its reason.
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
            if parameter.name == 'em_head_path':
                try:
                    self._heads.check(parameter.value)
                except ValueError as error:  # HeadError: missing, corrupt or tampered
                    return SetParametersResult(successful=False, reason=str(error))
                except Exception as error:  # numpy or the OS: refused all the same
                    return SetParametersResult(
                        successful=False,
                        reason=f'{parameter.value}: cannot load ({one_line(error)})')
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters) -> None:
        try:
            self._configure()
        except Exception as error:  # keeps the previous configuration
            self.record_error('parameter update', error)

    def _configure(self, starting: bool = False) -> None:
        value = {name: self.get_parameter(name).value for name in self._parameter_specs}
        if starting:  # auto: decided by the head given at start, never by a later one
            self._merge_kernels = resolve_merge_kernels(value['merge_kernels'],
                                                        bool(value['em_head_path']))
        self._config = PruningConfig(
            selection=value['selection'], num_modes=value['num_modes'],
            nms_distance_m=value['nms_distance_m'],
            merge_max_iterations=value['merge_max_iterations'], strict=value['strict'],
            latency_budget_ms=value['latency_budget_ms'], max_agents=value['max_agents'],
            max_input_modes=value['max_input_modes'], max_mode_steps=value['max_mode_steps'],
            class_nms_distance_m=tuple(value[f'nms_distance_{name}_m'] for name in CLASS_NAMES),
            min_probability=value['min_probability'], merge_kernels=self._merge_kernels)
        merge_passes(self._config.merge_kernels)  # compiled at start, not by a message
        self._publish_markers = value['publish_markers']
        self._heads.apply(value['em_head_path'], wait=starting)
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
            self._stats.drop('failed', one_line(error))
            self.record_error('forecast callback', error)
            return float('nan')

    def _process_serialized(self, data: bytes) -> float:
        started = self._processing_clock()
        self._stats.take()
        # Plain CDR of either byte order is read into numpy arrays and the output written
        # back as bytes: rclpy's conversion of every field to and from Python objects cost
        # more than the pruning, and it reads on past a nested count that does not fit.
        # The limits act before any pose.
        try:
            msg = self._input_interface.decode(data, self._config)
            check_frame_id(msg.header.frame_id)
        except UnsupportedEncapsulation as error:
            self._stats.refuse(UNSUPPORTED_ENCAPSULATION)
            self._stats.drop(UNSUPPORTED_ENCAPSULATION, str(error))
            self.get_logger().warning(
                f'dropped a message of {len(data)} bytes ({UNSUPPORTED_ENCAPSULATION}: '
                f'{error}; the node reads plain CDR, either byte order)',
                throttle_duration_sec=WARNING_THROTTLE_S)
            return float('nan')
        except Exception as error:  # CdrError (or a bug, counted the same way)
            self._stats.malformed += 1
            detail = str(error).splitlines()[0] if str(error) else type(error).__name__
            # A decoder's error may name its reason (FrameIdError does); else malformed.
            reason = getattr(error, 'reason', None)
            self._stats.drop(reason if isinstance(reason, str) else 'malformed', detail)
            self.get_logger().warning(
                f'dropped a message that is not a '
                f'{self._input_interface.message_class().__name__} ({len(data)} bytes: '
                f'{detail})', throttle_duration_sec=WARNING_THROTTLE_S)
            return float('nan')
        config = self._config
        budget_s = config.latency_budget_ms / 1000.0
        timing = Timing(self._processing_clock, self._costs,
                        started + budget_s if budget_s > 0 else None)
        result = prune_forecast_array(msg, config, self._head, timing, self._output_builder)
        publishing = self._processing_clock()
        self._output.publish(result.output.data)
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
        if self._publish_markers and self._markers.get_subscription_count() > 0:
            self._markers.publish(self._output_interface.draw(result.output))
        return elapsed_ms

    def _publish_diagnostics(self) -> None:
        try:
            self._report()
        except Exception as error:
            self.record_error('diagnostics', error)

    def _head_values(self, mismatch) -> list:
        head = self._heads.head
        waiting = []
        if self._heads.waiting_path:  # served once numba's kernels are loaded
            error = self._heads.loader_error
            waiting = [KeyValue(key='em_head_waiting', value=self._heads.waiting_path + (
                f' (kernels failed to load: {one_line(error)})' if error is not None
                else ' (loading the rescoring kernels)'))]
        if head is None:
            return waiting
        record = validated_for(head.config)
        text = ('nothing' if record is None else
                f'{", ".join(record.get("methods", ()))}; M={record.get("num_modes")}; '
                f'{record.get("nms_distance_m")} m')
        return waiting + [
            KeyValue(key='em_head_validated_for', value=text),
            KeyValue(key='em_head_mismatch', value=mismatch or ''),
            KeyValue(key='em_head_objective', value=describe_objective(head.config.training)),
            KeyValue(key='em_head_validation', value=describe_validation(head.config))]

    def _node_values(self) -> list:
        """Return the key-value pairs only this kind of node reports: its merge kernels."""
        return [KeyValue(key='merge_kernels', value=self._config.merge_kernels),
                KeyValue(key='merge_kernels_parameter',
                         value=self.get_parameter('merge_kernels').value)]

    def _lifecycle_state(self) -> str:
        """Return the lifecycle state /diagnostics reports: a plain node is unmanaged."""
        return UNMANAGED

    def _report(self) -> None:
        self._serving_head()  # a head whose kernels loaded runs, and is reported so
        error = self._heads.new_loader_error()
        if error is not None:  # counted (WARN) and logged once; the head keeps waiting
            self.record_error('loading the rescoring kernels', error)
        # An incompatible publisher stays unmatched: WARN for as long as one is left.
        unmatched = self._unmatched_input_publishers() if self._stats.qos_incompatible else 0
        status = pruning_status(
            f'{self.get_name()}: forecast pruning', self.get_fully_qualified_name(),
            self._stats, f'{self._config.selection}, {self._config.num_modes} modes',
            unmatched, self._head_mismatch or '',
            self._head_values(self._head_mismatch) + self._node_values(),
            self.get_parameter('diagnostics_error_periods').value, self._lifecycle_state())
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


def main(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner wta_pruner_node``."""
    prepare_process()
    return run_node(WtaPrunerNode, 'wta_pruner_node', args)


if __name__ == '__main__':
    sys.exit(main())
