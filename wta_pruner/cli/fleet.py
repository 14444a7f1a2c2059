"""``wta_pruner simulate-fleet``: a fleet of simulated logs, for the offline tools at scale."""

import sys

from wta_pruner.workbench.engine import add_engine_options, engine_for, using


def run_simulate_fleet(args, out=sys.stdout) -> int:
    """Write ``--logs`` simulated logs with seeds from ``--seed`` and their manifest."""
    from wta_pruner.tooling.simulation import check_scene_duration
    from wta_pruner.workbench.fleet import simulate_fleet
    if args.logs < 1:
        raise ValueError(f'--logs must be >= 1, got {args.logs}')
    check_scene_duration(args.duration)  # before a cluster starts
    with using(engine_for(args, args.logs)):
        print(simulate_fleet(args.out, args.logs, args.seed, args.duration), file=out)
    return 0


def add_fleet_commands(sub) -> None:
    """Register ``simulate-fleet`` and ``bench-fleet`` on the ``wta_pruner`` parser."""
    from wta_pruner.tooling.bench.fleet import add_bench_fleet_command
    add_bench_fleet_command(sub)
    parser = sub.add_parser('simulate-fleet', help='write many simulated logs (one seed each) '
                            'and a manifest of them')
    parser.add_argument('--out', required=True, help='folder to write the logs into')
    parser.add_argument('--logs', type=int, default=500, help='how many logs')
    parser.add_argument('--seed', type=int, default=0, help='seed of the first log; the '
                        'next ones count up')
    parser.add_argument('--duration', type=float, default=20.0, help='seconds of scene per log')
    add_engine_options(parser)
    parser.set_defaults(func=run_simulate_fleet)
