"""
``wta_pruner fit-em``: fit the one-step-EM probability head on logs with ground truth.

The logs should hold forecasts the upstream model did not train on. The forecasts are
split by track into train and validation; a head is trained for every feature set
(``--features``), head size (``--hidden``), training target (``--targets``: the E-step
responsibilities, or the same moved to the mode a selection keeps of each group) and
temperature of the grid (early stopping on the validation NLL of the NMS top-M, or for
the clustered target on the methods' brier-minFDE_M), and the one saved is
chosen for the selection methods it will serve (``--methods``, at ``--modes`` and
``--nms-distance``): among those heads and the identity (no change to the weights), by
those methods' validation brier-minFDE_M, never one worse than no head for any of
them. head.json records what it was validated for, with the scores before and after.
"""

import argparse
import sys

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.methods import GREEDY, NMS
from wta_pruner.tooling.tables import format_candidates

DEFAULT_METHODS = (GREEDY, NMS)  # what a head is for: rescoring, then picking


def fit_em_logs(logs, out_dir: str, modes: int = 5, nms_distance: float = 1.0,
                sigma: float = 1.0, temperatures=None, val_fraction: float = 0.2,
                hidden=(64,), epochs: int = 30, seed: int = 0, out=sys.stdout,
                methods=DEFAULT_METHODS, feature_sets=('all',),
                targets=('posterior', 'clustered')) -> dict:
    """Fit the head on ``logs`` for ``methods``, save it to ``out_dir``; return its record."""
    from wta_pruner.pruner.em_head import HeadConfig, save_head
    from wta_pruner.tooling.mcap_log import LogError
    from wta_pruner.workbench.em_fit import (DEFAULT_TEMPERATURES, fit_head, parse_feature_set,
                                             split_by_track)
    from wta_pruner.workbench.evaluation import describe_counts
    from wta_pruner.workbench.fleet import head_data_of_logs
    temperatures = DEFAULT_TEMPERATURES if temperatures is None else temperatures
    counts = {}
    try:
        data, left_out = head_data_of_logs(logs, counts)  # each log reduced on the engine
    except ValueError:
        named = ', '.join(logs) if len(logs) <= 3 else f'{len(logs)} logs'
        raise LogError(f'no forecasts with ground truth in {named} '
                       f'({describe_counts(counts)})') from None
    train, val = split_by_track(data, val_fraction, seed)
    num_modes, num_steps = data.probabilities.shape[1], data.positions.shape[2]
    print(f'fitting the EM head on {len(train)} forecasts, validating on {len(val)} '
          f'(K={num_modes}, T={num_steps}; {left_out} of another K, T or time step left '
          f'out; read {describe_counts(counts)})', file=out)
    hidden = [hidden] if isinstance(hidden, int) else list(hidden)
    config = HeadConfig(num_modes=num_modes, num_steps=num_steps, step_s=data.step_s,
                        hidden=hidden[0], sigma_m=sigma)
    head, report = fit_head(train, val, config, temperatures=temperatures,
                            epochs=epochs, seed=seed, selection_modes=modes,
                            nms_distance=nms_distance, methods=list(methods),
                            feature_sets=[parse_feature_set(f) for f in feature_sets],
                            hidden_sizes=hidden, targets=targets)
    save_head(head, out_dir)
    training = head.config.training
    print(f'validation brier-minFDE_{modes} per candidate (NMS {nms_distance:g} m):', file=out)
    print(format_candidates(training['candidates'], methods), file=out)
    print(f'chosen: {report.chosen}, never worse than no head for {", ".join(methods)} on '
          f'validation; validation NLL under the NMS top-{modes} '
          f'{report.val_nll_before:.3f} -> {report.val_nll_after:.3f}; '
          f'{report.seconds:.0f} s; saved {out_dir}', file=out)
    if report.chosen == 'identity':
        print('note: no head helped every method on validation, so the saved head leaves '
              'the weights as they are', file=sys.stderr)
    return training


def run_fit_em(args, out=sys.stdout) -> dict:
    """Run ``fit-em``."""
    return fit_em_logs(args.logs, args.out, args.modes, args.nms_distance, args.sigma,
                       args.temperatures, args.val_fraction, args.hidden, args.epochs,
                       args.seed, out, args.methods, args.features, args.targets)


def _feature_set(text: str) -> str:
    from wta_pruner.workbench.em_fit import parse_feature_set
    try:
        parse_feature_set(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def add_fit_em_command(sub) -> None:
    """Register ``fit-em`` on the ``wta_pruner`` parser."""
    from wta_pruner.pruner.head_features import GROUPS
    from wta_pruner.workbench.em import DEFAULT_TEMPERATURES, TARGETS
    from wta_pruner.workbench.engine import add_engine_options
    from wta_pruner.workbench.fleet import on_engine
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
    parser.add_argument('--epochs', type=int, default=30)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--shards', metavar='DIR',
                        help='keep the per-log shards of training data here (on a cluster: '
                             'a folder every worker can write); default: a temporary folder')
    add_engine_options(parser)
    parser.set_defaults(func=on_engine(run_fit_em))
