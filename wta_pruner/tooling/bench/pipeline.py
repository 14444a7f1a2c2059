"""The pipeline part: the installed node as its own process, over DDS on loopback."""

import contextlib
import os
import struct
import threading
import time
from typing import Optional

from wta_pruner.tooling.bench.node import _percentiles
from wta_pruner.tooling.bench.settings import MERGE, NUM_KEPT
from wta_pruner.tooling.processes import cpu_sample, cpu_use, resident_mb
from wta_pruner.tooling.simulated_log import forecast_message


class _Pipeline:
    """
    The publisher and the planner-side subscriber of the loopback pipeline.

    ``objects``: PredictedObjects in and out instead of ForecastArray, published and
    received as bytes (rclpy takes seconds to write or read one from Python objects; a
    planner reads it in C++).
    """

    def __init__(self, node, num_agents: int, seed: int, objects: bool = False,
                 pid: Optional[int] = None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64
        from wta_pruner.ros.interfaces import (DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC,
                                               DEFAULT_PROCESSING_TIME_TOPIC, forecast_qos)
        from wta_pruner.ros.parameters import NODE_NAME
        self.node = node
        self.pid = pid  # the node process, whose CPU each run reads from /proc
        self.objects = objects
        if objects:
            from autoware_perception_msgs.msg import PredictedObjects as message_class
            from wta_pruner.tooling.simulated_log import predicted_objects_message
            self.message = predicted_objects_message(num_agents, 80, seed)
            topics = (f'/{NODE_NAME}/input/objects', f'/{NODE_NAME}/output/objects')
        else:
            from wta_pruner_msgs.msg import ForecastArray as message_class
            self.message = forecast_message(num_agents, 80, seed)
            topics = (DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC)
        # Both ends here keep more than a planner's keep-last 1, so that a sample still
        # in flight is not replaced in our own writer's history, nor an output in our
        # reader's: only the node, with its own keep-last qos_depth, can drop a message.
        self.publisher = node.create_publisher(message_class, topics[0], forecast_qos(10))
        self.lock = threading.Lock()
        self.received = {}  # input stamp (ns) -> receipt (ns)
        self.outputs_total = 0
        self.selections = {}
        self.processing_ms = []
        self.diagnostics = {}
        self.output = node.create_subscription(message_class, topics[1], self._on_output,
                                               forecast_qos(100), raw=objects)
        self.timing = node.create_subscription(Float64, DEFAULT_PROCESSING_TIME_TOPIC,
                                               self._on_time, 100)
        self.status = node.create_subscription(DiagnosticArray, '/diagnostics',
                                               self._on_diagnostics, 10)

    def _on_output(self, msg) -> None:
        arrived = time.time_ns()
        if self.objects:  # the header stamp: the CDR's first 8 bytes; no selection field
            sec, nanosec = struct.unpack_from('<iI', msg, 4)
            selection = ''
        else:
            sec, nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
            selection = msg.selection
        stamp = sec * 1_000_000_000 + nanosec
        with self.lock:
            self.outputs_total += 1
            self.received[stamp] = arrived
            self.selections[selection] = self.selections.get(selection, 0) + 1

    def _on_time(self, msg) -> None:
        with self.lock:
            self.processing_ms.append(msg.data)

    def _on_diagnostics(self, msg) -> None:
        with self.lock:
            for status in msg.status:
                self.diagnostics.update({kv.key: kv.value for kv in status.values})

    def connected(self) -> bool:
        return (self.publisher.get_subscription_count() > 0
                and self.output.get_publisher_count() > 0)

    def send(self) -> int:
        from wta_pruner.ros.conversions import time_from_ns
        stamp = time.time_ns()
        if self.objects:
            data = bytearray(self.message)
            struct.pack_into('<iI', data, 4, *divmod(stamp, 1_000_000_000))
            self.publisher.publish(bytes(data))
            return stamp
        self.message.header.stamp = time_from_ns(stamp)
        self.publisher.publish(self.message)
        return stamp

    def drain(self, quiet_s: float = 1.0, timeout_s: float = 30.0) -> float:
        """Wait until no output has come for ``quiet_s``: a backlog from an overload is gone."""
        started = quiet_since = time.monotonic()
        last = None
        while time.monotonic() - started < timeout_s:
            with self.lock:
                count = self.outputs_total
            if count != last:
                last, quiet_since = count, time.monotonic()
            elif time.monotonic() - quiet_since >= quiet_s:
                break
            time.sleep(0.05)
        return time.monotonic() - started

    def _node_counts(self) -> tuple:
        """Return the node's (messages_received, messages_published) after a fresh report."""
        from wta_pruner.tooling.transport import poll_until
        with self.lock:
            self.diagnostics.clear()

        def reported():
            with self.lock:
                return 'messages_received' in self.diagnostics
        if not poll_until(reported, 3.0, 0.05):
            return None, None
        with self.lock:
            return (int(self.diagnostics['messages_received']),
                    int(self.diagnostics['messages_published']))

    def run(self, rate_hz: float, seconds: float, settle_s: float = 1.5) -> dict:
        """Publish at ``rate_hz`` for ``seconds``; count what came back, and where not."""
        received_before, published_before = self._node_counts()
        with self.lock:
            self.received.clear()
            self.selections.clear()
            self.processing_ms.clear()
        period = 1.0 / rate_hz
        cpu_before = cpu_sample(self.pid) if self.pid else None
        sent = []
        started = time.perf_counter()
        count = int(round(rate_hz * seconds))
        for index in range(count):
            delay = started + index * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent.append(self.send())
        elapsed = time.perf_counter() - started
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            with self.lock:
                if all(s in self.received for s in sent):
                    break
            time.sleep(0.02)
        time.sleep(0.2)  # a late duplicate or processing-time sample
        with self.lock:
            latencies = [(self.received[s] - s) / 1e6 for s in sent if s in self.received]
            processing = list(self.processing_ms)
            selections = dict(self.selections)
        cpu_after = cpu_sample(self.pid) if self.pid else None
        received_after, published_after = self._node_counts()
        node_in = node_out = None
        if received_before is not None and received_after is not None:
            node_in = received_after - received_before
            node_out = published_after - published_before
        return {'rate_hz': rate_hz, 'achieved_hz': (count - 1) / elapsed if count > 1 else None,
                'sent': len(sent), 'received': len(latencies),
                'drops': len(sent) - len(latencies), 'node_received': node_in,
                'node_published': node_out, 'e2e_ms': _percentiles(latencies),
                'node_ms': _percentiles(processing), 'selections': selections,
                'cpu': cpu_use(cpu_before, cpu_after, node_in if node_in else len(sent))}


@contextlib.contextmanager
def _running_pipeline(parameters: dict, seed: int, objects: bool = False,
                      num_agents: int = 64):
    """Start the installed node process and the bench's ends; yield (pipeline, process, env)."""
    import rclpy
    from rclpy.node import Node
    from wta_pruner.tooling.processes import (isolated_ros_environment, spin_in_background,
                                              start_node, stop_node)
    env = isolated_ros_environment()
    process = start_node(parameters, env)
    rclpy.init()
    node = Node('wta_pruner_bench')
    executor = spin_in_background(node)
    try:
        pipeline = _Pipeline(node, num_agents, seed, objects, process.pid)
        deadline = time.monotonic() + 30.0
        while not pipeline.connected() and time.monotonic() < deadline:
            if process.poll() is not None:
                raise RuntimeError(f'the node exited: {process.stdout.read()[-2000:]}')
            time.sleep(0.05)
        if not pipeline.connected():
            raise RuntimeError('the node did not connect to the bench topics in 30 s')
        time.sleep(0.5)  # reliable endpoints finish matching both ways
        pipeline.run(5.0, 1.0)  # warm-up: first messages load code and the head
        yield pipeline, process, env
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        stop_node(process)


def bench_objects_pipeline(rate_hz: float, seconds: float, num_objects: int, seed: int,
                           head: str, log) -> dict:
    """
    Stream PredictedObjects into the node process at ``rate_hz``: EM head, merge, M = 6.

    Return the run (as :func:`bench_pipeline`'s) with the node's parameters, or
    ``{'skipped': reason}`` without autoware_perception_msgs.
    """
    from wta_pruner.ros import autoware
    from wta_pruner.ros.parameters import PREDICTED_OBJECTS
    if not autoware.available():
        return {'skipped': 'autoware_perception_msgs is not importable'}
    parameters = {'selection': MERGE, 'num_modes': NUM_KEPT, 'diagnostics_period_s': 0.5,
                  'input_type': PREDICTED_OBJECTS, 'output_type': PREDICTED_OBJECTS,
                  'em_head_path': head}
    with _running_pipeline(parameters, seed, objects=True, num_agents=num_objects) as (
            pipeline, process, _):
        run = pipeline.run(rate_hz, seconds)
        run.update(resident_mb(process.pid))
        with pipeline.lock:  # where inputs were lost: the node counts gaps it saw
            run['diagnostics'] = {k: v for k, v in pipeline.diagnostics.items()
                                  if k.startswith(('messages_', 'processing_time'))}
    run.update({'objects': num_objects, 'parameters': parameters, 'seconds': seconds})
    log(f'  PredictedObjects, {num_objects} objects at {rate_hz:g} Hz for {seconds:g} s: sent '
        f'{run["sent"]}, node took {run["node_received"]}, published {run["node_published"]}, '
        f'received {run["received"]}')
    return run


def bench_pipeline(rates, first_seconds: float, sweep_seconds: float, seed: int, head: str,
                   budget_run: dict, log, sustain: Optional[tuple] = None,
                   node_parameters: Optional[dict] = None) -> dict:
    """Run the installed node as a process; publish into it; receive its outputs here."""
    from rclpy.parameter_client import AsyncParameterClient
    from wta_pruner.tooling.processes import node_executable, set_parameters
    from wta_pruner.ros.parameters import NODE_NAME
    parameters = {'selection': MERGE, 'num_modes': NUM_KEPT, 'diagnostics_period_s': 0.5}
    parameters.update(node_parameters or {})
    if head:
        parameters['em_head_path'] = head
    with _running_pipeline(parameters, seed) as (pipeline, process, env):
        node = pipeline.node
        result = {'executable': node_executable(), 'domain_id': env['ROS_DOMAIN_ID'],
                  'parameters': parameters, 'runs': []}
        plan = [(rates[0], first_seconds)] + [(rate, sweep_seconds) for rate in rates[1:]]
        highest = None
        for rate, seconds in plan:
            run = pipeline.run(rate, seconds)
            run.update(resident_mb(process.pid))
            result['runs'].append(run)
            log(f'  {rate:5.0f} Hz: sent {run["sent"]}, received {run["received"]}, e2e p50 '
                f'{run["e2e_ms"]["p50"] or float("nan"):.1f} p99 '
                f'{run["e2e_ms"]["p99"] or float("nan"):.1f} ms, RSS {run["rss_mb"]} MB')
            if run['drops']:
                break
            highest = rate
        result['highest_rate_without_drops_hz'] = highest
        # The sweep ends on an overload: let its backlog drain before the next run.
        result['drained_s'] = pipeline.drain()
        if sustain:
            rate, seconds = sustain
            run = pipeline.run(rate, seconds)
            run.update(resident_mb(process.pid))
            run['sustained'] = True
            result['sustained_run'] = run
            log(f'  sustained {rate:g} Hz for {seconds:g} s: sent {run["sent"]}, received '
                f'{run["received"]}, node took {run["node_received"]}')
            pipeline.drain()
        if budget_run:
            client = AsyncParameterClient(node, NODE_NAME)
            if not client.wait_for_services(timeout_sec=10.0):
                raise RuntimeError('no parameter services on the node')
            set_parameters(client, budget_run['parameters'])
            run = pipeline.run(budget_run['rate_hz'], budget_run['seconds'])
            time.sleep(0.6)  # one more diagnostics report
            with pipeline.lock:
                diagnostics = dict(pipeline.diagnostics)
            run.update(resident_mb(process.pid))
            run['parameters'] = budget_run['parameters']
            run['diagnostics'] = {k: v for k, v in diagnostics.items()
                                  if k.startswith(('budget_', 'applied_', 'processing_time'))}
            result['budget_run'] = run
            log(f'  budget run {budget_run["parameters"]} at {budget_run["rate_hz"]:g} Hz: '
                f'{run["selections"]}, drops {run["drops"]}')
    return result


def use_large_shm_transport() -> str:
    """
    Point every later DDS participant, here and in child processes, at the shipped profile.

    ``config/fastdds_shm_large.xml``: shared memory only, so nothing leaves the machine,
    with a 64 MB segment instead of 512 KB. Return the profile's path.
    """
    from ament_index_python.packages import get_package_share_directory
    path = os.path.join(get_package_share_directory('wta_pruner'), 'config',
                        'fastdds_shm_large.xml')
    if not os.path.isfile(path):
        raise RuntimeError(f'{path} missing: build with tools/dev.sh setup')
    # Read once per process, when its first participant is made; child processes too.
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
    os.environ['RMW_FASTRTPS_USE_QOS_FROM_XML'] = '0'
    return path
