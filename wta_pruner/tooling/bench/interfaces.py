"""
The interfaces part: the node on PredictedObjects beside ForecastArray, and bare rclpy.

For each size (objects x 64 paths x 80 poses) and selection: the node's processing of a
serialized ForecastArray (with covariances) and of the same forecasts as a serialized
PredictedObjects, each from bytes in to bytes published, alternating, each after an
idle pause as in a stream and on a fresh copy of the bytes (as a subscription callback
gets them from rclpy's take, just written); and beside them the bare rclpy cost of the
PredictedObjects message: ``deserialize_message``, keep the first M paths of each
object, and ``serialize_message`` (what a node that uses rclpy's messages cannot avoid).
With ``big_endian``, a third node takes the big-endian twins of the PredictedObjects
bytes (each value's bytes reversed), alternating with the other two.
"""

import time

from wta_pruner.tooling.bench.kernels import _time_once
from wta_pruner.tooling.bench.node import _percentiles
from wta_pruner.tooling.bench.settings import NUM_KEPT

NUM_STEPS = 80
_PAYLOADS = 4  # different messages per size, cycled


def bare_rclpy_objects_cost(data: bytes, num_modes: int = NUM_KEPT) -> None:
    """Deserialize PredictedObjects with rclpy, keep M paths per object, serialize it."""
    from autoware_perception_msgs.msg import PredictedObjects
    from rclpy.serialization import deserialize_message, serialize_message
    msg = deserialize_message(data, PredictedObjects)
    for obj in msg.objects:
        obj.kinematics.predicted_paths = obj.kinematics.predicted_paths[:num_modes]
    serialize_message(msg)


def bench_interfaces(sizes, variants: dict, messages: int, bare_messages: int, seed: int,
                     log, pause_s: float = 0.0, num_steps: int = NUM_STEPS,
                     big_endian: bool = False) -> dict:
    """
    Time the node on both interfaces at each size and variant; rclpy's bare cost per size.

    ``num_steps`` poses per path (64 paths per object); ``big_endian``: PredictedObjects
    in big-endian CDR too, by a third node.

    Return ``{'rows': [...], 'skipped': reason or None}``; without autoware_perception_msgs
    the part is skipped with the reason.
    """
    from wta_pruner.ros import autoware
    if not autoware.available():
        return {'rows': [], 'skipped': 'autoware_perception_msgs is not importable (source '
                'test_install/local_setup.bash after tools/dev.sh test builds it)'}
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from wta_pruner.ros.node import WtaPrunerNode
    from wta_pruner.ros.parameters import PREDICTED_OBJECTS
    from wta_pruner.ros.predicted_objects_cdr import swap_byte_order
    from wta_pruner.tooling.simulated_log import forecast_message, predicted_objects_message
    rows = []
    context = Context()
    rclpy.init(context=context)
    try:
        for size in sizes:
            forecasts = [serialize_message(forecast_message(size, num_steps, seed + i))
                         for i in range(_PAYLOADS)]
            objects = [predicted_objects_message(size, num_steps, seed + i)
                       for i in range(_PAYLOADS)]
            bare_ms = []
            for i in range(bare_messages):
                time.sleep(pause_s)
                bare_ms.append(1e3 * _time_once(
                    lambda: bare_rclpy_objects_cost(objects[i % _PAYLOADS])))
            bare = _percentiles(bare_ms)
            log(f'  {size} objects: bare rclpy p50 '
                + (f'{bare["p50"]:.0f} ms' if bare_ms else 'not timed (--bare-messages 0)')
                + f' ({len(objects[0]) / 1e6:.1f} MB PredictedObjects, '
                f'{len(forecasts[0]) / 1e6:.1f} MB ForecastArray)')
            for name, parameters in variants.items():
                nodes = {
                    'forecast_array': WtaPrunerNode(context=context, parameter_overrides=[
                        Parameter(k, value=v) for k, v in parameters.items()]),
                    'predicted_objects': WtaPrunerNode(
                        context=context, namespace='bench_objects', parameter_overrides=[
                            Parameter(k, value=v) for k, v in {
                                **parameters, 'input_type': PREDICTED_OBJECTS,
                                'output_type': PREDICTED_OBJECTS}.items()])}
                payloads = {'forecast_array': forecasts, 'predicted_objects': objects}
                if big_endian:
                    nodes['big_endian'] = WtaPrunerNode(
                        context=context, namespace='bench_objects_be', parameter_overrides=[
                            Parameter(k, value=v) for k, v in {
                                **parameters, 'input_type': PREDICTED_OBJECTS,
                                'output_type': PREDICTED_OBJECTS}.items()])
                    payloads['big_endian'] = [swap_byte_order(data) for data in objects]
                times = {kind: [] for kind in nodes}
                try:
                    for kind, node in nodes.items():
                        for warm_up in payloads[kind][:2]:
                            node.process_serialized(warm_up)
                    for i in range(messages):
                        for kind, node in nodes.items():
                            time.sleep(pause_s)
                            # A fresh copy, as rclpy's take writes the bytes the
                            # subscription callback gets just before it runs.
                            data = bytes(memoryview(payloads[kind][i % _PAYLOADS]))
                            times[kind].append(node.process_serialized(data))
                    counts = {kind: node.message_counts() for kind, node in nodes.items()}
                finally:
                    for node in nodes.values():
                        node.destroy_node()
                native, theirs = (_percentiles(times[kind])
                                  for kind in ('forecast_array', 'predicted_objects'))
                row = {'variant': name, 'parameters': parameters, 'objects': size,
                       'steps': num_steps,
                       'messages': messages, 'bare_messages': bare_messages,
                       'forecast_array_ms': native, 'predicted_objects_ms': theirs,
                       'bare_rclpy_ms': bare, 'counts': counts,
                       'objects_over_forecasts_p99': theirs['p99'] / native['p99'],
                       'objects_over_bare_p99': (theirs['p99'] / bare['p99'] if bare_ms
                                                 else None),
                       'bytes': {'predicted_objects': len(objects[0]),
                                 'forecast_array': len(forecasts[0])}}
                big = ''
                if big_endian:
                    swapped = row['predicted_objects_big_endian_ms'] = _percentiles(
                        times['big_endian'])
                    row['big_over_little_endian_p99'] = swapped['p99'] / theirs['p99']
                    big = (f', big-endian p50 {swapped["p50"]:.2f} p99 '
                           f'{swapped["p99"]:.2f} ms')
                rows.append(row)
                log(f'  {size:3d} {name:>9}: ForecastArray p50 {native["p50"]:.2f} p99 '
                    f'{native["p99"]:.2f} ms, PredictedObjects p50 {theirs["p50"]:.2f} p99 '
                    f'{theirs["p99"]:.2f} ms{big}')
    finally:
        context.try_shutdown()
    return {'rows': rows, 'skipped': None}
