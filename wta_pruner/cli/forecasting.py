"""
Commands around the reference forecaster: train it, forecast logs, show the WTA failure.

Thin: the options, and calls of the drivers in :mod:`wta_pruner.workbench.experiments`.

- ``train-forecaster``: fit the K-mode WTA model (or the direct-M reference) on tracks.
- ``forecast``: write a log of its forecasts with the observed tracks as ground truth.
- ``wta-report``: the failure the pruner exists for, measured on such logs.
- ``eth-ucy``: all of it for the five leave-one-scene-out ETH/UCY splits.
"""

import json
import sys

from wta_pruner.pruner import methods as registry
from wta_pruner.workbench import datasets
from wta_pruner.workbench.engine import add_engine_options
from wta_pruner.workbench.experiments import (eth_ucy_experiment, finetune_model,
                                              forecast_tracks, format_wta_reports,
                                              highway_experiment, read_tracks,
                                              saved_seed_results, split_parts, train_model,
                                              UsageError, write_seed_spread)
from wta_pruner.workbench.fleet import on_engine, wta_report_of_logs


def train(args, out=sys.stdout) -> dict:
    """Run ``train-forecaster``."""
    parts = split_parts(args.eth_ucy, args.scene, args.tracks, args.step, args.split,
                        args.seed)
    return train_model(parts, args.out, args.history, args.future, args.step, args.modes,
                       args.hidden, args.agent_type, args.epochs, args.seed, out)


def finetune(args, out=sys.stdout) -> dict:
    """Run ``finetune-forecaster``: the paper's one-step EM inside a saved model."""
    from wta_pruner.workbench.forecaster import load_model
    model = load_model(args.model)
    parts = split_parts(args.eth_ucy, args.scene, args.tracks, model.config.step_s,
                        args.split, args.seed)
    return finetune_model(model, parts, args.out, args.methods, args.modes, args.nms_distance,
                          args.temperatures, args.em_hidden, args.epochs, args.seed, out)


def forecast(args, out=sys.stdout) -> dict:
    """Run ``forecast``: the tracks of a split part or of files, into a log."""
    from wta_pruner.workbench.forecaster import load_model
    model = load_model(args.model)
    if args.eth_ucy:
        if not args.scene:
            raise UsageError('--eth-ucy needs --scene')
        tracks = datasets.eth_ucy_split(args.eth_ucy, args.scene)[args.part]
    elif args.tracks:
        tracks = read_tracks(args.tracks, model.config.step_s)
    else:
        raise UsageError('give --tracks FILE... or --eth-ucy ROOT --scene NAME')
    return forecast_tracks(args.model, tracks, args.out, out, model)


def wta_report(args, out=sys.stdout) -> dict:
    """Print (and write as JSON) the WTA failure report of logs."""
    from wta_pruner.workbench.evaluation import describe_counts
    counts = {}
    report = wta_report_of_logs(args.logs, args.modes, args.nms_distance, counts)
    print(format_wta_reports({'logs': report}), file=out)
    print(f'read {describe_counts(counts)}', file=out)
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump(report, stream, indent=2)
    return report


def seed_spread_command(args, out=sys.stdout) -> dict:
    """Run ``seed-spread``: the spread over seeds from what earlier runs saved."""
    reports, em_results, ablations = saved_seed_results(args.out, args.seeds)
    return write_seed_spread(args.out, reports, em_results, out, ablations)


def shared_experiment_options(parser) -> None:
    """Register the options the eth-ucy and highway experiments share."""
    add_engine_options(parser, min_tasks=2)  # a run is minutes: a cluster pays from two
    parser.add_argument('--modes', type=int, default=5, help='M')
    parser.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    parser.add_argument('--hidden', type=int, default=256)
    parser.add_argument('--epochs', type=int, default=60)
    parser.add_argument('--seeds', type=int, nargs='+', default=[0],
                        help='training seeds of the forecasters and heads, each (scene, '
                        'seed) a task on the engine; with more than one, the spread over '
                        'them (seed 0 in --out, seed s in --out/seed_s)')
    parser.add_argument('--retrain', action='store_true', help='ignore saved models')
    parser.add_argument('--no-em', dest='em', action='store_false',
                        help='skip fitting and evaluating the EM head')
    parser.add_argument('--no-finetune', dest='finetune', action='store_false',
                        help="skip the paper's finetune of the forecaster beside the head")
    parser.add_argument('--temperatures', type=float, nargs='+',
                        default=[1.0, 3.0, 10.0, 30.0], help='E-step temperature grid')
    parser.add_argument('--ablation', action='store_true',
                        help='also fit one head per feature set and per temperature and '
                             'score each on the test part (ablation.json)')


def add_commands(sub) -> None:
    """Register the forecaster commands on the ``wta_pruner`` parser."""
    def track_source(parser):
        parser.add_argument('--tracks', nargs='+', metavar='FILE',
                            help='ETH/UCY .txt (frame id x y) or CSV (t,agent_id,x,y) files')
        parser.add_argument('--eth-ucy', metavar='ROOT',
                            help='ETH/UCY folder with the eth/hotel/univ/zara1/zara2 splits')
        parser.add_argument('--scene', choices=datasets.ETH_UCY_SCENES,
                            help='with --eth-ucy: the leave-one-out split')

    training = sub.add_parser('train-forecaster', help='train the K-mode WTA forecaster')
    track_source(training)
    training.add_argument('--out', required=True, help='model folder to write')
    training.add_argument('--split', choices=('time', 'agent'), default='time',
                          help='with --tracks: how to hold out validation data')
    training.add_argument('--history', type=int, default=8, help='observed steps H')
    training.add_argument('--future', type=int, default=12, help='future steps T')
    training.add_argument('--step', type=float, default=0.4, help='seconds per step')
    training.add_argument('--modes', type=int, default=64,
                          help='K (64; 5 gives the direct-M reference model)')
    training.add_argument('--hidden', type=int, default=256)
    training.add_argument('--agent-type', type=int, default=2)
    training.add_argument('--epochs', type=int, default=60)
    training.add_argument('--seed', type=int, default=0)
    training.set_defaults(func=train)

    tuning = sub.add_parser('finetune-forecaster',
                            help="the paper's one-step EM: finetune a probability head inside "
                            'a saved model, trajectories frozen')
    track_source(tuning)
    tuning.add_argument('--model', required=True, help='folder from train-forecaster')
    tuning.add_argument('--out', required=True, help='model folder to write')
    tuning.add_argument('--split', choices=('time', 'agent'), default='time',
                        help='with --tracks: how to hold out validation data')
    tuning.add_argument('--methods', nargs='+', choices=registry.names(),
                        default=['greedy', 'nms'], help='the selection methods it will serve')
    tuning.add_argument('--modes', type=int, default=5, help='M it will serve')
    tuning.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    tuning.add_argument('--temperatures', type=float, nargs='+', default=[1.0, 3.0, 10.0])
    tuning.add_argument('--em-hidden', type=int, default=64)
    tuning.add_argument('--epochs', type=int, default=10)
    tuning.add_argument('--seed', type=int, default=0)
    tuning.set_defaults(func=finetune)

    forecasting = sub.add_parser('forecast', help="write a log of the model's forecasts")
    track_source(forecasting)
    forecasting.add_argument('--model', required=True, help='folder from train-forecaster')
    forecasting.add_argument('--part', choices=('train', 'val', 'test'), default='test',
                             help='with --eth-ucy: which part of the split')
    forecasting.add_argument('--out', required=True, help='MCAP log to write')
    forecasting.set_defaults(func=forecast)

    report = sub.add_parser('wta-report', help='measure the WTA failure on forecast logs')
    report.add_argument('logs', nargs='+', help='logs written by forecast, folders of them or '
                        'manifests (one path per line)')
    report.add_argument('--modes', type=int, default=5, help='M')
    report.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    report.add_argument('--json', help='also write the report here')
    add_engine_options(report)
    report.set_defaults(func=on_engine(wta_report))

    experiment = sub.add_parser('eth-ucy', help='train, forecast and report every ETH/UCY split')
    experiment.add_argument('--data', default='../shared/data/eth_ucy', help='ETH/UCY root')
    experiment.add_argument('--out', default='out/eth_ucy', help='models, logs and JSON')
    experiment.add_argument('--scenes', nargs='+', choices=datasets.ETH_UCY_SCENES,
                            default=list(datasets.ETH_UCY_SCENES))
    shared_experiment_options(experiment)
    experiment.set_defaults(func=eth_ucy_experiment)

    highway = sub.add_parser('highway', help='the eth-ucy experiment on synthetic highway '
                             'vehicles (lane changes at 25-36 m/s, 10 Hz, split by time)')
    highway.add_argument('--out', default='out/highway', help='models, logs and JSON')
    highway.add_argument('--data-seed', type=int, default=0, help='seed of the traffic')
    highway.add_argument('--duration', type=float, default=600.0, help='seconds of traffic')
    shared_experiment_options(highway)
    highway.set_defaults(func=highway_experiment)

    spread = sub.add_parser('seed-spread', help='the spread over seeds of what eth-ucy or '
                            'highway runs saved (seed_spread.json), without running them')
    spread.add_argument('--out', required=True, help='the --out of those runs')
    spread.add_argument('--seeds', type=int, nargs='+', required=True)
    spread.set_defaults(func=seed_spread_command)
