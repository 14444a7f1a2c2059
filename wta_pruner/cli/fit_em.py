"""
``wta_pruner fit-em``: fit the one-step-EM probability head on logs with ground truth.

The logs should hold forecasts the upstream model did not train on. The forecasts are
split by track into train and validation; the head is fitted (temperature chosen and
early stopping on validation NLL), and the validation scores of greedy and NMS before
and after rescoring are printed, with a plain warning when the head does not help.
"""

import sys


from wta_pruner.cli.tables import format_table
from wta_pruner.pruner.methods import GREEDY, NMS, select
from wta_pruner.workbench.evaluation import evaluate

VALIDATION_METHODS = (GREEDY, NMS)  # what the head is for: rescoring, then picking


def selection_scores(data, probabilities, num_modes: int, nms_distance: float,
                     sigma_m: float) -> dict:
    """Return NLL of the top-M mixture and brier-minFDE_M of greedy and NMS."""
    from wta_pruner.workbench.em_fit import selected_nll
    scores = {}
    for method in VALIDATION_METHODS:
        kept = select(data.positions, probabilities, data.covariances, method=method,
                      num_modes=num_modes, nms_distance=nms_distance)
        metrics = evaluate(kept.positions, kept.probabilities, data.truth, data.valid)
        scores[method] = {'nll': selected_nll(data, probabilities, num_modes, nms_distance,
                                              sigma_m, method),
                          'brier_min_fde': metrics.means()['brier_min_fde']}
    return scores


def fit_em_logs(logs, out_dir: str, modes: int = 5, nms_distance: float = 1.0,
                sigma: float = 1.0, temperatures=None, val_fraction: float = 0.2,
                hidden: int = 64, epochs: int = 30, seed: int = 0, out=sys.stdout) -> dict:
    """Fit the head on ``logs``, save it to ``out_dir``, report; returns the summary."""
    from wta_pruner.workbench.em_fit import DEFAULT_TEMPERATURES
    temperatures = DEFAULT_TEMPERATURES if temperatures is None else temperatures
    from wta_pruner.pruner.em_head import HeadConfig, rescore, save_head
    from wta_pruner.ros.log_data import logs_with_truth
    from wta_pruner.ros.mcap_log import LogError
    from wta_pruner.workbench.em_fit import fit_head, head_data, split_by_track

    counts = {}
    try:
        data, left_out = head_data(logs_with_truth(logs, counts=counts))
    except ValueError:
        raise LogError(f'no forecasts with ground truth in {", ".join(logs)}') from None
    skipped = left_out + counts['skipped_no_truth'] + counts['skipped_invalid']
    train, val = split_by_track(data, val_fraction, seed)
    num_modes, num_steps = data.probabilities.shape[1], data.positions.shape[2]
    print(f'fitting the EM head on {len(train)} forecasts, validating on {len(val)} '
          f'(K={num_modes}, T={num_steps}; {skipped} forecasts skipped: no ground truth, '
          f'another K/T or invalid values)', file=out)
    config = HeadConfig(num_modes=num_modes, num_steps=num_steps, step_s=data.step_s,
                        hidden=hidden, sigma_m=sigma)
    head, report = fit_head(train, val, config, temperatures=temperatures,
                            epochs=epochs, seed=seed, selection_modes=modes,
                            nms_distance=nms_distance)
    save_head(head, out_dir)
    before = selection_scores(val, val.probabilities, modes, nms_distance,
                              sigma)
    new = rescore(head, val.positions, val.probabilities, val.current, val.headings)
    after = selection_scores(val, new, modes, nms_distance, sigma)
    print(f'temperature {report.temperature:g} (responsibility entropy '
          f'{report.entropy_nats:.2f} nats); validation NLL under the NMS top-{modes} '
          f'{report.val_nll_before:.3f} -> {report.val_nll_after:.3f}; '
          f'{report.seconds:.0f} s; saved {out_dir}', file=out)
    print(f'validation, M={modes}, NMS {nms_distance:g} m:', file=out)
    print(format_table(('method', 'NLL before', 'NLL after', 'brier-minFDE before',
                        'brier-minFDE after'),
                       [(method, *(f'{scores[method][key]:.3f}'
                                   for key in ('nll', 'brier_min_fde')
                                   for scores in (before, after)))
                        for method in VALIDATION_METHODS]), file=out)
    improved = all(after[m]['nll'] < before[m]['nll']
                   and after[m]['brier_min_fde'] < before[m]['brier_min_fde']
                   for m in VALIDATION_METHODS)
    if not improved:
        print('warning: the head does not improve both NLL and brier-minFDE of greedy and NMS '
              "on validation; check that the logs were not the forecaster's training data",
              file=sys.stderr)
    return {'temperature': report.temperature, 'entropy_nats': report.entropy_nats,
            'before': before, 'after': after, 'improved': improved}


def run_fit_em(args, out=sys.stdout) -> dict:
    """Run ``fit-em``."""
    return fit_em_logs(args.logs, args.out, args.modes, args.nms_distance, args.sigma,
                       args.temperatures, args.val_fraction, args.hidden, args.epochs,
                       args.seed, out)


def add_fit_em_command(sub) -> None:
    """Register ``fit-em`` on the ``wta_pruner`` parser."""
    from wta_pruner.workbench.em_fit import DEFAULT_TEMPERATURES
    parser = sub.add_parser('fit-em', help='fit the one-step-EM probability head on logs')
    parser.add_argument('logs', nargs='+', help='forecast logs with ground truth')
    parser.add_argument('--out', required=True, help='head folder to write')
    parser.add_argument('--modes', type=int, default=5, help='M for the validation report')
    parser.add_argument('--nms-distance', type=float, default=1.0, help='metres')
    parser.add_argument('--sigma', type=float, default=1.0,
                        help='isotropic sigma (m) for forecasts without covariances')
    parser.add_argument('--temperatures', type=float, nargs='+',
                        default=list(DEFAULT_TEMPERATURES))
    parser.add_argument('--val-fraction', type=float, default=0.2)
    parser.add_argument('--hidden', type=int, default=64)
    parser.add_argument('--epochs', type=int, default=30)
    parser.add_argument('--seed', type=int, default=0)
    parser.set_defaults(func=run_fit_em)
