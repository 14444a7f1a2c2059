"""
The ``wta_pruner`` command: simulate, replay, record, demo.

Every command that reads a log turns a malformed or truncated file into a one-line
error and exit status 2, never a traceback.
"""

import argparse
import os
import signal
import sys
import time

from wta_pruner.tooling.mcap_log import LogError

EXIT_USAGE = 2
EXIT_TERMINATED = 128 + signal.SIGTERM  # stopped by a signal before the end (143)


def _parse_pairs(pairs, what):
    mapping = {}
    for pair in pairs or ():
        source, sep, target = pair.partition(':=')
        if not sep or not source or not target:
            raise argparse.ArgumentTypeError(f'{what} must look like FROM:=TO, got {pair!r}')
        mapping[source] = target
    return mapping


def _positive_float(text):
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f'must be > 0, got {text}')
    return value


def _non_negative_float(text):
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f'must be >= 0, got {text}')
    return value


def _init_ros(ros_args):
    import rclpy
    rclpy.init(args=['wta_pruner'] + (['--ros-args'] + ros_args if ros_args else []))


def cmd_simulate(args) -> int:
    """Write the deterministic demo log."""
    from wta_pruner.tooling.simulated_log import write_simulated_log
    from wta_pruner.tooling.simulation import SimulationConfig
    config = SimulationConfig(seed=args.seed, duration_s=args.duration)
    summary = write_simulated_log(args.out, config, forecast_topic=args.forecast_topic,
                                  track_topic=args.track_topic)
    print(summary)
    return 0


def cmd_parameters(args) -> int:
    """Print the node's parameters: config/wta_pruner.yaml, or the README's table."""
    from wta_pruner.ros import parameters
    print(parameters.params_yaml() if args.format == 'yaml' else parameters.markdown_table(),
          end='')
    return 0


def cmd_replay(args) -> int:
    """Publish a log's topics at recorded timing; SIGINT or SIGTERM stop it at once."""
    from rclpy.node import Node
    from wta_pruner.tooling.mcap_log import LogReader
    from wta_pruner.tooling.transport import LogPlayer

    reader = LogReader(args.log)
    remap = _parse_pairs(args.remap, '--remap')
    # Which signal stopped the replay, for its exit status (130 or 143): rclpy's handlers,
    # installed next, shut the context down and then call these.
    received = []
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, lambda signum, _: received.append(signum))
    _init_ros(args.ros_args)  # rclpy's handlers shut the context down on SIGINT and SIGTERM
    import rclpy
    node = Node('wta_pruner_replay')
    try:
        player = LogPlayer(node, reader, topics=args.topics or None, remap=remap,
                           rate=args.rate, max_gap_s=args.max_gap)
        print(f'replaying {args.log} at rate {args.rate:g}; a gap in log time over '
              f'{args.max_gap:g} s is played as {args.max_gap:g} s (--max-gap)', flush=True)
        if args.wait_for_subscribers > 0 and not player.wait_for_subscribers(
                args.wait_for_subscribers) and node.context.ok():
            print(f'warning: not every topic had a subscriber after '
                  f'{args.wait_for_subscribers:g} s; playing anyway', file=sys.stderr)
        report = player.play()
        if node.context.ok():
            # Give reliable transport a moment to deliver the last samples.
            time.sleep(0.2)
        print(f'replayed {args.log} at rate {args.rate:g}:')
        print('\n'.join(report.lines()))
        stopped = not node.context.ok()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if not stopped:
        return 0
    return 128 + received[0] if received else EXIT_TERMINATED


def cmd_record(args) -> int:
    """Record topics into an MCAP file until stopped."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from wta_pruner.tooling.mcap_log import LogWriter
    from wta_pruner.tooling.transport import TopicRecorder

    types = _parse_pairs(args.type, '--type')
    _init_ros(args.ros_args)
    import rclpy
    node = Node('wta_pruner_record')
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    writer = LogWriter(args.out)
    try:
        recorder = TopicRecorder(node, writer, args.topics, types=types)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        started = time.monotonic()
        deadline = started + args.duration if args.duration > 0 else float('inf')
        try:
            while not stop and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
                if recorder.missing:
                    recorder.wait_for_types(0.0)
                if args.count > 0 and recorder.counts and not recorder.missing and all(
                        count >= args.count for count in recorder.counts.values()):
                    break
        except KeyboardInterrupt:
            pass
        if recorder.missing:
            print(f'warning: never saw a publisher of {", ".join(recorder.missing)}; '
                  f'not recorded (give --type TOPIC:=pkg/msg/Type)', file=sys.stderr)
        print(f'recorded {args.out}:')
        for topic, count in sorted(recorder.counts.items()):
            print(f'{count:8d}  {topic}')
    finally:
        writer.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def cmd_demo(args) -> int:
    """Run the node on the demo log and print the per-method table."""
    from wta_pruner.cli.demo import run_demo
    return run_demo(args)


def cmd_toy(args) -> int:
    """Run the paper's 2D example (its Figure 3) and write the six-panel figure."""
    from wta_pruner.workbench.toy import NUM_MERGED, plot_toy, run_toy, WEIGHTS
    result = run_toy(args.seed)
    plot_toy(result, args.out)

    def top(fit, count=NUM_MERGED):
        order = fit.weights.argsort()[::-1][:count]
        return ', '.join(f'({x:.1f}, {y:.1f}) {w:.2f}' for (x, y), w in zip(
            fit.means[order], fit.weights[order]))
    print(f'true components (weights {", ".join(f"{w:g}" for w in WEIGHTS)}); top '
          f'{NUM_MERGED} modes by weight:')
    for name in ('gmm', 'kmeans', 'wta', 'wta_em', 'merged'):
        print(f'  {name:>7}: {top(getattr(result, name))}')
    print(f'wrote {args.out}')
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of every subcommand."""
    from wta_pruner.tooling.bench.command import add_bench_command
    from wta_pruner.cli.convert_head import add_convert_head_command
    from wta_pruner.cli.evaluate import add_evaluate_command
    from wta_pruner.cli.fit_em import (add_em_diagnose_command, add_fit_em_command,
                                       add_guard_power_command)
    from wta_pruner.cli.fleet import add_fleet_commands
    from wta_pruner.cli.forecasting import add_commands as add_forecasting_commands
    from wta_pruner.tooling.log_data import DEFAULT_TRACK_TOPIC
    from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC
    from wta_pruner.tooling.transport import DEFAULT_MAX_GAP_S

    parser = argparse.ArgumentParser(
        prog='wta_pruner', description='Prune 64-mode trajectory forecasts: tools and demo.')
    sub = parser.add_subparsers(dest='command', required=True)

    simulate = sub.add_parser('simulate', help='write the deterministic demo log')
    simulate.add_argument('--out', required=True, help='MCAP file to write')
    simulate.add_argument('--seed', type=int, default=0)
    simulate.add_argument('--duration', type=float, default=20.0, help='seconds of scene')
    simulate.add_argument('--forecast-topic', default=DEFAULT_INPUT_TOPIC)
    simulate.add_argument('--track-topic', default=DEFAULT_TRACK_TOPIC)
    simulate.set_defaults(func=cmd_simulate)

    replay = sub.add_parser('replay', help='publish a log at recorded timing')
    replay.add_argument('log', help='MCAP file (rosbag2 style)')
    replay.add_argument('--rate', type=_positive_float, default=1.0,
                        help='speed factor (2 = twice)')
    replay.add_argument('--topics', nargs='+', help='only these topics (default: all)')
    replay.add_argument('--remap', nargs='+', metavar='FROM:=TO', help='publish FROM on TO')
    replay.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SECONDS',
                        help='first wait until every topic has a subscriber')
    replay.add_argument('--max-gap', type=_non_negative_float, default=DEFAULT_MAX_GAP_S,
                        metavar='SECONDS',
                        help='play a gap in log time longer than this as this long '
                        f'(default {DEFAULT_MAX_GAP_S:g}; inf: as recorded)')
    replay.set_defaults(func=cmd_replay)

    record = sub.add_parser('record', help='record topics into an MCAP file')
    record.add_argument('out', help='MCAP file to write')
    record.add_argument('topics', nargs='+', help='topics to record')
    record.add_argument('--type', nargs='+', metavar='TOPIC:=TYPE',
                        help='type of a topic not yet published, e.g. /x:=std_msgs/msg/Float64')
    record.add_argument('--duration', type=float, default=0.0,
                        help='stop after this many seconds (default: until Ctrl-C)')
    record.add_argument('--count', type=int, default=0,
                        help='stop once every topic has this many messages')
    record.set_defaults(func=cmd_record)

    demo = sub.add_parser('demo', help='run the node on the demo log; print a table per method')
    demo.add_argument('--out-dir', default='out/demo', help='where logs and the PNG go')
    demo.add_argument('--seed', type=int, default=0)
    demo.add_argument('--modes', type=int, default=6, help='M, modes kept per agent')
    demo.add_argument('--nms-distance', type=float, default=2.5, help='metres')
    demo.add_argument('--rate', type=_positive_float, default=2.0, help='replay speed factor')
    demo.set_defaults(func=cmd_demo)

    table = sub.add_parser('parameters', help="print the node's parameter table as the "
                           'params file or as the README table')
    table.add_argument('--format', choices=('yaml', 'markdown'), default='yaml')
    table.set_defaults(func=cmd_parameters)

    toy = sub.add_parser('toy', help="the paper's minimal 2D example (Figure 3)")
    toy.add_argument('--out', default='toy.png', help='PNG to write')
    toy.add_argument('--seed', type=int, default=0)
    toy.set_defaults(func=cmd_toy)

    add_forecasting_commands(sub)
    add_fit_em_command(sub)
    add_em_diagnose_command(sub)
    add_guard_power_command(sub)
    add_convert_head_command(sub)
    add_evaluate_command(sub)
    add_bench_command(sub)
    add_fleet_commands(sub)
    return parser


def _exit_status(result) -> int:
    return result if isinstance(result, int) else 0


def main(argv=None) -> int:
    """Entry point of the ``wta_pruner`` command."""
    from wta_pruner.workbench.reproducible import pin_math_libraries
    pin_math_libraries()  # before torch first computes: reproducible training
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if '--ros-args' in argv:
        index = argv.index('--ros-args')
        argv, ros_args = argv[:index], argv[index + 1:]
    parser = build_parser()
    args = parser.parse_args(argv)
    args.ros_args = ros_args
    try:
        return _exit_status(args.func(args))
    except (LogError, OSError, ValueError) as error:
        # CheckpointError, UsageError and bad track files are ValueErrors or LogErrors.
        if os.environ.get('WTA_PRUNER_DEBUG'):
            raise
        text = str(error).strip().splitlines()
        print(f'wta_pruner {args.command}: error: {text[0] if text else type(error).__name__}',
              file=sys.stderr)
        return EXIT_USAGE
    except argparse.ArgumentTypeError as error:
        parser.error(str(error))
    except KeyboardInterrupt:
        return 130


if __name__ == '__main__':
    sys.exit(main())
