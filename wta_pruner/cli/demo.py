"""
The main job: the node, started as ``ros2 run`` would, prunes a replayed demo log.

1. ``wta_pruner simulate`` writes the built-in demo log (deterministic by seed).
2. The node starts from ``<prefix>/lib/wta_pruner/wta_pruner_node``, in its own
   process, on a private ROS domain, DDS on loopback only.
3. For each method the demo sets ``selection`` on the running node through its
   parameter service, replays the log's forecasts into it at recorded timing, and
   records what the node publishes into an MCAP file.
4. It scores the recorded outputs against the log's own ground truth and prints a
   table per method, and writes a PNG of a few agents.
"""

import os
import sys
import time

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient

from wta_pruner.cli.report import evaluate_log, format_demo_table, plot_examples
from wta_pruner.pruner import methods as registry
from wta_pruner.ros.interfaces import (DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC,
                                       DEFAULT_PROCESSING_TIME_TOPIC)
from wta_pruner.ros.parameters import NODE_NAME
from wta_pruner.tooling.log_data import FORECAST_TYPE, load_tracks
from wta_pruner.tooling.mcap_log import LogReader, LogWriter
from wta_pruner.tooling.processes import (isolated_ros_environment, node_executable,
                                          set_parameters, spin_in_background, start_node,
                                          stop_node)
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.tooling.transport import LogPlayer, TopicRecorder

READY_TIMEOUT_S = 20.0


def record_one_method(node: Node, reader: LogReader, out_path: str, rate: float,
                      expected: int) -> dict:
    """Replay the forecasts into the node and record its outputs; returns counts."""
    with LogWriter(out_path) as writer:
        recorder = TopicRecorder(node, writer, [DEFAULT_OUTPUT_TOPIC,
                                                DEFAULT_PROCESSING_TIME_TOPIC],
                                 types={DEFAULT_OUTPUT_TOPIC: FORECAST_TYPE,
                                        DEFAULT_PROCESSING_TIME_TOPIC: 'std_msgs/msg/Float64'})
        player = LogPlayer(node, reader, topics=[DEFAULT_INPUT_TOPIC], rate=rate)
        if not (player.wait_for_subscribers(READY_TIMEOUT_S)
                and recorder.wait_for_publishers(READY_TIMEOUT_S)):
            raise RuntimeError('the node did not connect to the demo topics in time')
        time.sleep(0.5)  # let reliable endpoints finish matching both ways
        report = player.play()
        deadline = time.monotonic() + 10.0
        while (recorder.counts[DEFAULT_OUTPUT_TOPIC] < expected
               and time.monotonic() < deadline):
            time.sleep(0.05)
        counts = dict(recorder.counts)
        recorder.close()
    counts['sent'] = sum(report.sent.values())
    return counts


def run_demo(args) -> int:
    """Run the demo; prints the table, returns the exit status."""
    out_dir = os.path.abspath(args.out_dir)
    os.makedirs(out_dir, exist_ok=True)
    log_path = os.path.join(out_dir, 'demo_input.mcap')
    print(write_simulated_log(log_path, SimulationConfig(seed=args.seed)))
    env = isolated_ros_environment()
    print(f'node: {node_executable()} (ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}, '
          f'discovery on localhost)')
    process = start_node({'selection': registry.names()[0], 'num_modes': args.modes,
                          'nms_distance_m': float(args.nms_distance),
                          'publish_markers': 'true'}, env)
    rclpy.init()
    node = Node('wta_pruner_demo')
    executor = spin_in_background(node)
    reader = LogReader(log_path)
    expected = reader.message_counts.get(DEFAULT_INPUT_TOPIC, 0)
    outputs = {}
    try:
        client = AsyncParameterClient(node, NODE_NAME)
        if not client.wait_for_services(timeout_sec=READY_TIMEOUT_S):
            raise RuntimeError('the node did not start (no parameter services)')
        for method in registry.names():
            set_parameters(client, {'selection': method})
            path = os.path.join(out_dir, f'output_{method}.mcap')
            counts = record_one_method(node, reader, path, args.rate, expected)
            print(f'{method:>6}: replayed {counts["sent"]} forecast messages, recorded '
                  f'{counts[DEFAULT_OUTPUT_TOPIC]} outputs -> {path}')
            outputs[method] = path
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        node_output = stop_node(process)
    if process.returncode not in (0, -15):
        print(node_output, file=sys.stderr)

    tracks = load_tracks(reader)
    rows = [evaluate_log(reader, tracks, 'input (all 64 modes)')]
    for method, path in outputs.items():
        output_reader = LogReader(path)
        row = evaluate_log(output_reader, tracks, method)
        times = [float(msg.data) for _, msg in output_reader.decoded(
            [DEFAULT_PROCESSING_TIME_TOPIC])]
        row.update(node_ms_p50=float(np.percentile(times, 50)) if times else float('nan'),
                   node_ms_p99=float(np.percentile(times, 99)) if times else float('nan'))
        rows.append(row)
    print()
    print(format_demo_table(rows))
    png = os.path.join(out_dir, 'demo.png')
    plot_examples(png, reader, {m: LogReader(p) for m, p in outputs.items()}, tracks)
    print(f'\nwrote {png}')
    return 0 if all(r['messages'] == expected for r in rows[1:]) else 1
