"""
``wta_pruner fit-em``: fit the one-step-EM probability head on logs with ground truth.

The logs should hold forecasts the upstream model did not train on. The forecasts are
split by track into train and validation; a head is trained for every feature set
(``--features``), head size (``--hidden``), training target (``--targets``: the E-step
responsibilities, or the same moved to the mode a selection keeps of each group) and
temperature of the grid (early stopping on the validation NLL of the NMS top-M, or for
the clustered target on the methods' brier-minFDE_M), and the one saved is
chosen for the selection methods it will serve (``--methods``, at ``--modes`` and
``--nms-distance``) among those heads and the identity (no change to the weights). By
default (``--objective guarded``) a head qualifies only when, for each of those
methods, its kept set is not worse than no head's in brier-minFDE_M, minFDE_M and the
top-M NLL, each within ``--tolerance`` (relative, 0.5 %) at 95 % confidence, and its
brier-minFDE_M shown better (paired per forecast, Student's t over at least 20 tracks),
on out-of-fold figures over every track (``--folds``, 5: each candidate trained once per
fold); the qualifying one with the best brier-minFDE_M is kept, the identity when none
qualifies. The table shows each guarded figure's bound and each candidate's verdict, and
the last line what the chosen head does (or which figure refused the best candidate).
``guard-power`` measures how often this guard keeps heads that help or hurt.
``--objective brier_min_fde`` (or ``min_fde``, ``nll``) chooses on that figure alone,
never worse than no head in it (``brier_min_fde`` is the choice before the guard).
Then each method gets a temperature for its kept modes' probabilities, fitted on
validation, where that lowers their ECE within the same guard (``--no-calibration``:
none). head.json records the objective, what the head was validated for and the
validation figures of no head, of the head and as served.
"""

import argparse
import sys

from wta_pruner.pruner import methods as registry
from wta_pruner.workbench.log_commands import DEFAULT_METHODS, fit_em_logs


def run_fit_em(args, out=sys.stdout) -> dict:
    """Run ``fit-em``."""
    return fit_em_logs(args.logs, args.out, args.modes, args.nms_distance, args.sigma,
                       args.temperatures, args.val_fraction, args.hidden, args.epochs,
                       args.seed, out, args.methods, args.features, args.targets,
                       args.objective, args.tolerance, args.calibrate,
                       memory_mb=args.memory, folds=args.folds)


def _feature_set(text: str) -> str:
    from wta_pruner.workbench.em_fit import parse_feature_set
    try:
        parse_feature_set(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def add_fit_em_command(sub) -> None:
    """Register ``fit-em`` on the ``wta_pruner`` parser."""
    from wta_pruner.pruner.em_head import GUARDED, OBJECTIVES
    from wta_pruner.pruner.feature_layout import GROUPS
    from wta_pruner.workbench.em import (DEFAULT_FOLDS, DEFAULT_TEMPERATURES,
                                         DEFAULT_TOLERANCE, TARGETS)
    from wta_pruner.workbench.engine import add_engine_options
    from wta_pruner.workbench.fleet import (check_fit_memory, DEFAULT_FIT_MEMORY_MB,
                                            MIN_FIT_MEMORY_MB, on_engine)
    parser = sub.add_parser('fit-em', help='fit the one-step-EM probability head on logs')
    parser.add_argument('logs', nargs='+', help='forecast logs with ground truth, folders of '
                        'them or manifests (one path per line)')
    parser.add_argument('--out', required=True, help='head folder to write')
    parser.add_argument('--methods', nargs='+', choices=registry.names(),
                        default=list(DEFAULT_METHODS),
                        help='the selection methods the head will serve')
    parser.add_argument('--modes', type=int, default=5, help='M the head will serve')
    parser.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    parser.add_argument('--sigma', type=float, default=1.0,
                        help='isotropic sigma (m) for forecasts without covariances')
    parser.add_argument('--temperatures', type=float, nargs='+',
                        default=list(DEFAULT_TEMPERATURES))
    parser.add_argument('--val-fraction', type=float, default=0.2)
    parser.add_argument('--hidden', type=int, nargs='+', default=[64],
                        help='head sizes to try (hidden units)')
    parser.add_argument('--features', nargs='+', default=['all'], type=_feature_set,
                        metavar='SET',
                        help='feature sets to try: all, or groups joined by + of '
                             f'{", ".join(GROUPS)}')
    parser.add_argument('--targets', nargs='+', choices=TARGETS, default=list(TARGETS),
                        help="what to train towards, each a candidate: posterior, the paper's "
                             'E-step responsibilities; clustered, the same moved to the mode a '
                             'selection keeps of each group within --nms-distance')
    parser.add_argument('--objective', choices=OBJECTIVES, default=GUARDED,
                        help='what the head is chosen by: guarded (default), the best '
                             'brier-minFDE of the heads not worse than no head in '
                             'brier-minFDE, minFDE and NLL for any method; or one of these '
                             'alone (brier_min_fde: the choice before the guard)')
    parser.add_argument('--tolerance', type=_tolerance, default=DEFAULT_TOLERANCE,
                        help='the guard: how much worse than no head a figure may be at 95 %% '
                             'confidence, relative (0.005: 0.5 %%; for NLL of at least 1 nat)')
    parser.add_argument('--folds', type=int, default=DEFAULT_FOLDS,
                        help='choose the head by the guard on out-of-fold figures over this '
                             'many folds of tracks, every candidate trained once per fold '
                             '(1: on the validation split alone; default %(default)s)')
    parser.add_argument('--no-calibration', dest='calibrate', action='store_false',
                        help="fit no temperature for the kept modes' probabilities")
    parser.add_argument('--epochs', type=int, default=30)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--shards', metavar='DIR',
                        help='keep the per-log shards of training data here (on a cluster: '
                             'a folder every worker can write); default: a temporary folder')
    parser.add_argument('--memory', type=float, default=DEFAULT_FIT_MEMORY_MB,
                        metavar='MB',
                        help="what the fit's working arrays may take above the interpreter; "
                             'a set beyond an eighth of it is read from the shards a chunk '
                             'at a time and trained on a window of rows at a time (default '
                             f'%(default)s, at least {MIN_FIT_MEMORY_MB})')
    add_engine_options(parser)
    on_logs = on_engine(run_fit_em)

    def checked(args, *rest, **options):
        check_fit_memory(args.memory)  # one line, before the logs or a cluster
        return on_logs(args, *rest, **options)
    checked.__doc__ = run_fit_em.__doc__
    parser.set_defaults(func=checked)


def _tolerance(text: str) -> float:
    value = float(text)
    if not (value >= 0 and value < float('inf')):
        raise argparse.ArgumentTypeError(f'must be a finite number >= 0, got {text}')
    return value


def run_em_diagnose(args, out=sys.stdout) -> dict:
    """Run ``em-diagnose``: what limits the head, on held-out logs, scored on test logs."""
    from wta_pruner.pruner.checkpoint import json_ready
    from wta_pruner.workbench.log_truth import logs_with_truth
    from wta_pruner.tooling.mcap_log import LogError
    from wta_pruner.workbench.em_diagnosis import diagnose
    from wta_pruner.workbench.em_fit import head_data
    try:
        data, _ = head_data(logs_with_truth(args.logs))
        test, _ = head_data(logs_with_truth(args.test))
    except ValueError:
        raise LogError('no forecasts with ground truth in the logs') from None
    diagnosis = diagnose(data, test, args.modes, args.nms_distance, args.methods,
                         args.experiments, args.checkpoints, args.seed, progress=sys.stderr)
    print(format_diagnosis(diagnosis), file=out)
    result = {'settings': diagnosis.settings, 'rows': diagnosis.rows}
    if args.json:
        import json
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump(json_ready(result), stream, indent=2)
    return result


def format_diagnosis(diagnosis) -> str:
    """Lay out a diagnosis: test figures per method, and whether the guard passes a head."""
    from wta_pruner.tooling.tables import format_table
    from wta_pruner.workbench.em_diagnosis import DIAGNOSIS_COLUMNS
    methods = diagnosis.settings['methods']
    header = ['row'] + [f'{m} {title}' for m in methods for _, title, _ in DIAGNOSIS_COLUMNS]
    header += [f'{m} guard' for m in methods]
    lines = []
    for name, row in diagnosis.rows.items():
        cells = [name] + [f'{row["test"][m][key]:{spec}}' for m in methods
                          for key, _, spec in DIAGNOSIS_COLUMNS]
        cells += [('-' if row['passes'] is None else 'pass' if row['passes'][m] else 'fail')
                  for m in methods]
        lines.append(cells)
    settings = diagnosis.settings
    return '\n'.join([
        format_table(header, lines),
        f'test figures of the kept {settings["num_modes"]} modes (NMS '
        f'{settings["nms_distance_m"]:g} m): brier-minFDE, minFDE (m), top-M NLL (nats), ECE; '
        f'guard: whether the default guard passes the head on validation; heads trained on '
        f'{settings["train_forecasts"]} forecasts, validated on {settings["val_forecasts"]}, '
        f'tested on {settings["test_forecasts"]}, no early stopping, @epochs'])


def add_em_diagnose_command(sub) -> None:
    """Register ``em-diagnose`` on the ``wta_pruner`` parser."""
    from wta_pruner.workbench.em_diagnosis import CHECKPOINTS, EXPERIMENTS
    parser = sub.add_parser('em-diagnose', help='what limits the EM head: heads of each '
                            'target, size, amount of data and input weights, and the oracle')
    parser.add_argument('logs', nargs='+', help='held-out forecast logs with ground truth '
                        '(as for fit-em)')
    parser.add_argument('--test', nargs='+', required=True, help='logs to score on')
    parser.add_argument('--methods', nargs='+', choices=registry.names(),
                        default=list(DEFAULT_METHODS))
    parser.add_argument('--modes', type=int, default=5)
    parser.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    parser.add_argument('--experiments', nargs='+', choices=EXPERIMENTS,
                        default=list(EXPERIMENTS))
    parser.add_argument('--checkpoints', type=int, nargs='+', default=list(CHECKPOINTS),
                        help='epochs at which each head is scored')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--json', help='also write the rows here')
    parser.set_defaults(func=run_em_diagnose)


def run_guard_power(args, out=sys.stdout) -> dict:
    """Run ``guard-power``: how often the guard keeps heads that help or hurt."""
    from wta_pruner.workbench.guard_power import format_power, guard_power, VARIANTS
    from wta_pruner.pruner.checkpoint import json_ready
    from wta_pruner.workbench.fleet import expand_logs
    tests = args.tests or list(VARIANTS)
    result = guard_power(expand_logs(args.train), expand_logs(args.pool),
                         args.methods, args.modes, args.nms_distance, args.sizes, args.runs,
                         args.held_out, args.tolerance, args.seed, tests, args.epochs,
                         progress=sys.stderr)
    settings = result['settings']
    print(format_power(result, args.sizes, tests), file=out)
    print(f'acceptance rate % [95 % Wilson interval] over {args.runs} validation sets per '
          f'size, drawn by track from {result["rest"]} forecasts; true effect: change of '
          f'the mean on {result["held_out"]} held-out forecasts ({result["held_out_tracks"]} '
          f'tracks); hurts: worse than {100 * settings["tolerance"]:g} % in a figure; helps: '
          'brier >= 5 % better, minFDE and NLL not worse', file=out)
    if args.json:
        import json
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump(json_ready(result), stream, indent=2)
    return result


def add_guard_power_command(sub) -> None:
    """Register ``guard-power`` on the ``wta_pruner`` parser."""
    from wta_pruner.workbench.em import GUARD_VARIANTS as VARIANTS
    parser = sub.add_parser('guard-power', help="measure the EM head's guard as a test: how "
                            'often it keeps heads that help or hurt, on simulated logs')
    parser.add_argument('--train', nargs='+', required=True,
                        help='logs to train the heads on (as fit-em)')
    parser.add_argument('--pool', nargs='+', required=True,
                        help='other logs: the pool validation sets are drawn from and the '
                             'true effects measured on')
    parser.add_argument('--methods', nargs='+', choices=registry.names(),
                        default=['greedy', 'nms'])
    parser.add_argument('--modes', type=int, default=5)
    parser.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    parser.add_argument('--sizes', type=int, nargs='+', default=[200, 800, 3000],
                        help='validation forecasts per run')
    parser.add_argument('--runs', type=int, default=200, help='validation sets per size')
    parser.add_argument('--held-out', type=int, default=20000,
                        help='forecasts held out to measure the true effects')
    parser.add_argument('--tolerance', type=float, default=None)
    parser.add_argument('--tests', nargs='+', choices=list(VARIANTS), default=None,
                        help='the guards to measure (default: every one)')
    parser.add_argument('--epochs', type=int, default=25)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--json', help='also write the rates here')
    parser.set_defaults(func=run_guard_power)
