"""The ``bench`` command: run the parts, print the tables, write the JSON."""

import gc
import os
import sys
import tempfile
import time

from wta_pruner.tooling.bench.interfaces import bench_interfaces
from wta_pruner.tooling.bench.kernels import bench_kernels, make_head
from wta_pruner.tooling.bench.node import bench_node, bench_worst_case
from wta_pruner.tooling.bench.pipeline import (bench_objects_pipeline, bench_pipeline,
                                               use_large_shm_transport)
from wta_pruner.tooling.bench.report import format_tables, machine_info, write_report
from wta_pruner.tooling.bench.settings import AGGREGATE, COMPILED, GREEDY, MERGE, NMS, NUMPY


def run_bench(args) -> int:
    """Run the bench; print the tables, write the JSON; return the exit status."""
    def log(text):
        print(text, file=sys.stderr, flush=True)
    from wta_pruner.tooling.processes import isolated_ros_environment
    from wta_pruner.ros.process import keep_freed_memory
    isolated_ros_environment()  # before any ROS context: loopback, a domain of its own
    # As the node's own process does (wta_pruner.ros.node.main), so that the node part
    # here measures the node: allocator thresholds, one torch thread, a frozen heap. The
    # bare ROS cost is measured in the same process, with the same settings.
    allocator_tuned = keep_freed_memory()
    from wta_pruner.tooling.processes import limit_blas_threads
    blas_threads_before = limit_blas_threads(1)  # one BLAS thread, as the node's process
    import torch
    torch.set_num_threads(1)
    quick = args.quick
    report = {'command': ' '.join(['wta_pruner'] + sys.argv[1:]),
              'machine': machine_info(), 'quick': quick, 'allocator_tuned': allocator_tuned,
              'blas_threads_before': blas_threads_before,
              'transport': args.transport, 'kernels': []}
    started = time.perf_counter()
    if not args.skip_kernels:
        log('kernels')
        report['kernels'] = bench_kernels(
            (1, 16) if quick else tuple(args.agents), (12,) if quick else tuple(args.steps),
            repeats=2 if quick else 5, min_seconds=0.0 if quick else 0.3, seed=args.seed,
            log=log, em_hidden=args.em_hidden, mtr_path=args.mtr)
    with tempfile.TemporaryDirectory() as folder:
        if args.transport == 'large-shm':
            report['transport_profile'] = use_large_shm_transport()
        head = os.path.join(folder, 'head')
        make_head(head, 80, args.em_hidden)
        gc.freeze()
        if args.startup:
            log('start-up and idle memory of the node process')
            from wta_pruner.tooling.bench.startup import bench_startup
            report['startup'] = bench_startup(args.startup, head, log)
        if args.head_swap:
            log('head swaps while the node prunes')
            from wta_pruner.tooling.bench.startup import bench_head_swap
            report['head_swap'] = bench_head_swap(args.head_swap, folder, log, args.em_hidden)
        if not args.skip_node:
            log('node')
            variants = {GREEDY: {'selection': GREEDY}, NMS: {'selection': NMS},
                        MERGE: {'selection': MERGE},
                        'merge, compiled': {'selection': MERGE, 'merge_kernels': COMPILED},
                        AGGREGATE: {'selection': AGGREGATE},
                        'aggregate, compiled': {'selection': AGGREGATE,
                                                'merge_kernels': COMPILED},
                        f'auto, {args.node_budget_ms:g} ms': {
                            'selection': 'auto', 'latency_budget_ms': args.node_budget_ms},
                        # merge_kernels auto: compiled with a head, numpy without
                        'em+merge': {'selection': MERGE, 'em_head_path': head},
                        'em+merge, numpy': {'selection': MERGE, 'em_head_path': head,
                                            'merge_kernels': NUMPY}}
            report['node'] = bench_node(variants, 8 if quick else args.node_messages,
                                        args.seed, log,
                                        0.0 if quick else args.node_pause_ms / 1000.0)
            report['node_pause_ms'] = 0.0 if quick else args.node_pause_ms
        if not args.skip_interfaces:
            log('interfaces: PredictedObjects beside ForecastArray')
            variants = {NMS: {'selection': NMS}, MERGE: {'selection': MERGE},
                        'em+nms': {'selection': NMS, 'em_head_path': head},
                        'em+merge': {'selection': MERGE, 'em_head_path': head}}
            report['interfaces'] = bench_interfaces(
                (2,) if quick else tuple(args.interface_sizes), variants,
                3 if quick else args.interface_messages, 2 if quick else args.bare_messages,
                args.seed, log, 0.0 if quick else args.node_pause_ms / 1000.0,
                args.interface_steps, args.big_endian)
            report['interfaces']['pause_ms'] = 0.0 if quick else args.node_pause_ms
        if not args.skip_objects_pipeline:
            log('PredictedObjects pipeline')
            report['objects_pipeline'] = bench_objects_pipeline(
                args.objects_pipeline_hz, 1.0 if quick else args.objects_pipeline_seconds,
                2 if quick else args.objects_pipeline_objects, args.seed, head, log)
        if args.worst_case:
            log('worst case within the limits')
            report['worst_case'] = bench_worst_case(1 if quick else 3, args.seed, log)
        if not args.skip_pipeline:
            log('pipeline')
            rates = (10.0,) if quick else tuple(args.rates)
            budget_run = None if quick else {
                'rate_hz': 20.0, 'seconds': args.sweep_seconds,
                'parameters': {'selection': 'auto', 'latency_budget_ms': args.budget_ms}}
            report['pipeline'] = bench_pipeline(
                rates, 1.0 if quick else args.first_seconds,
                1.0 if quick else args.sweep_seconds, args.seed, head, budget_run, log,
                None if quick or not args.sustain_seconds else (args.sustain_hz,
                                                                args.sustain_seconds),
                {name: value for name, value in (('input_queue_depth', args.input_queue_depth),
                                                 ('qos_depth', args.output_depth),
                                                 ('merge_kernels', args.merge_kernels))
                 if value is not None})
    report['load_average_end'] = list(os.getloadavg())
    report['seconds'] = time.perf_counter() - started
    text = format_tables(report)
    print(text)
    if args.out:
        write_report(args.out, report, text)
        print(f'\nwrote {args.out} ({report["seconds"]:.0f} s)')
    return 0


def add_bench_command(sub) -> None:
    """Register ``bench`` on the ``wta_pruner`` subcommand parser ``sub``."""
    parser = sub.add_parser(
        'bench', help='time the kernels, the node and a loopback pipeline; write JSON',
        description='Kernels against per-agent implementations and a memory copy, the '
        'node against the bare ROS cost of the same message, and the installed node in a '
        'loopback pipeline at rising rates. One run, so ratios are comparable.')
    parser.add_argument('--quick', action='store_true',
                        help='a few small cases and a short pipeline: checks that it runs')
    parser.add_argument('--out', default='out/bench/bench.json', help='JSON file to write')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--agents', type=int, nargs='+', default=[1, 16, 64, 256],
                        help='agent counts N of the kernel part')
    parser.add_argument('--steps', type=int, nargs='+', default=[12, 80],
                        help='forecast steps T of the kernel part')
    parser.add_argument('--em-hidden', type=int, default=64,
                        help="the EM head's hidden units (fit-em --hidden)")
    parser.add_argument('--node-messages', type=int, default=100,
                        help='messages per node variant')
    parser.add_argument('--node-pause-ms', type=float, default=50.0,
                        help='idle before each timed message of the node part, as at 20 Hz')
    parser.add_argument('--rates', type=float, nargs='+',
                        default=[10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 100.0],
                        help='pipeline rates, Hz: the first, then up to the first drop')
    parser.add_argument('--first-seconds', type=float, default=10.0,
                        help='seconds at the first rate')
    parser.add_argument('--sweep-seconds', type=float, default=5.0,
                        help='seconds at each further rate')
    parser.add_argument('--sustain-hz', type=float, default=20.0,
                        help='rate of the long pipeline run, after the sweep')
    parser.add_argument('--sustain-seconds', type=float, default=60.0,
                        help='seconds of the long pipeline run; 0: none')
    parser.add_argument('--input-queue-depth', type=int, default=None,
                        help="the pipeline node's input_queue_depth (default: the node's)")
    parser.add_argument('--output-depth', type=int, default=None,
                        help="the pipeline node's qos_depth, its outputs' (default: the node's)")
    parser.add_argument('--merge-kernels', choices=(NUMPY, COMPILED), default=None,
                        help="the pipeline node's merge_kernels (default: the node's)")
    parser.add_argument('--budget-ms', type=float, default=30.0,
                        help='latency_budget_ms of the pipeline auto run at 20 Hz')
    parser.add_argument('--node-budget-ms', type=float, default=15.0,
                        help='latency_budget_ms of the node part auto variant')
    parser.add_argument('--transport', choices=('default', 'large-shm'), default='default',
                        help='DDS transport: Fast DDS defaults, or config/fastdds_shm_large.xml '
                        '(shared memory only, 64 MB segment) for this process and the node')
    parser.add_argument('--interface-sizes', type=int, nargs='+', default=[16, 32, 64],
                        help='objects (agents) per message of the interfaces part, each of '
                        '64 paths of --interface-steps poses')
    parser.add_argument('--interface-steps', type=int, default=80,
                        help='poses per path of the interfaces part (80; 256 with 256 objects '
                        'is the largest PredictedObjects the default limits accept)')
    parser.add_argument('--big-endian', action='store_true',
                        help='interfaces part: also a node on the big-endian twins of the '
                        'PredictedObjects messages')
    parser.add_argument('--interface-messages', type=int, default=100,
                        help='messages per interface, size and selection')
    parser.add_argument('--bare-messages', type=int, default=10,
                        help="calls of rclpy's bare PredictedObjects cost per size (seconds "
                        'each at 64 objects; 0: not timed)')
    parser.add_argument('--objects-pipeline-hz', type=float, default=10.0,
                        help='rate of the PredictedObjects pipeline run (EM head, merge)')
    parser.add_argument('--objects-pipeline-seconds', type=float, default=60.0,
                        help='seconds of the PredictedObjects pipeline run')
    parser.add_argument('--objects-pipeline-objects', type=int, default=64,
                        help='objects per message of the PredictedObjects pipeline run')
    parser.add_argument('--worst-case', action='store_true',
                        help='also time the worst message the default limits accept')
    parser.add_argument('--head-swap', type=int, default=0, metavar='RUNS',
                        help='start a node without a head RUNS times and swap its head '
                        'twice while it prunes 16 agents at 20 Hz: answer, longest output '
                        'gap, time until rescoring, inputs lost')
    parser.add_argument('--startup', type=int, default=0, metavar='RUNS',
                        help='start the node process RUNS times without and with an EM '
                             'head: time until it prunes, idle resident memory')
    parser.add_argument('--skip-kernels', action='store_true', help='no kernel part')
    parser.add_argument('--mtr', metavar='MOTION_UTILS_PY', default=None,
                        help='mtr/utils/motion_utils.py of MTR (sshaoshuai/MTR, fetched beside '
                        'the project, never part of it): the kernel part times its batch_nms '
                        '(torch on one thread) beside ours, as the row mtr_nms'),
    parser.add_argument('--skip-node', action='store_true', help='no node part')
    parser.add_argument('--skip-interfaces', action='store_true',
                        help='no interfaces part: the node on PredictedObjects beside '
                        'ForecastArray (needs autoware_perception_msgs)')
    parser.add_argument('--skip-objects-pipeline', action='store_true',
                        help='no PredictedObjects pipeline run (needs autoware_perception_msgs)')
    parser.add_argument('--skip-pipeline', action='store_true', help='no pipeline part')
    parser.set_defaults(func=run_bench)
