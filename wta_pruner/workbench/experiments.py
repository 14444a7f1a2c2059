"""
The experiments: train, forecast, score and fit on tracks and logs, and their text.

The drivers of ``train-forecaster``, ``finetune-forecaster``, ``forecast``,
``wta-report``, ``eth-ucy``, ``highway`` and ``seed-spread`` (the command line parses
and calls them), and the (scene, seed) runs as tasks on the engine:

``eth-ucy`` and ``highway`` train, forecast and score each split for each seed (the
command's ``run_scene``, ``eth_ucy_scene``); the runs share nothing but files in their
own folders, so each is one task. Each trains on one thread
(:mod:`wta_pruner.workbench.reproducible`) with the settings the command pinned, which
the workers inherit, so a run gives the same models and numbers on a worker as in turn
in one process; a machine with C cores runs C of them at once. On a worker of one
thread, what a run writes to stderr (its training's epoch lines) goes to
``<scene>.log`` in its seed's folder, so that the command shows one progress line over
the runs.
"""

import contextlib
from dataclasses import dataclass, replace
import io
import json
import os
import sys
from typing import Optional

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.tooling.tables import format_candidates, format_table
from wta_pruner.workbench import datasets, engine as engines, scoring
from wta_pruner.workbench.fleet import wta_report_of_logs


@dataclass(frozen=True)
class SceneTask:
    """One (scene, seed) run of an experiment."""

    run: object  # (args, seed, folder, scene, make_parts, shape, out) -> (report, EM, ablation)
    args: object  # the command's options
    seed: int
    folder: str
    scene: str
    make_parts: object  # () -> the split's train/val/test tracks
    shape: dict


@contextlib.contextmanager
def stderr_to_file(path: str):
    """Send this process's stderr (file descriptor 2, so C libraries' too) to ``path``."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, 'a') as log:
            os.dup2(log.fileno(), 2)
            try:
                yield
            finally:
                sys.stderr.flush()
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def run_scene(task: SceneTask) -> tuple:
    """Run one (scene, seed) (a task: runs on a worker); return its results and text."""
    from wta_pruner.workbench.reproducible import pin_math_libraries
    pin_math_libraries()  # as the command did before torch first computes
    text = io.StringIO()
    os.makedirs(task.folder, exist_ok=True)
    # Only where the worker runs one task at a time (one thread, as the engine's local
    # workers do) is its stderr this run's alone.
    alone = _worker_threads() == 1
    with stderr_to_file(os.path.join(task.folder, f'{task.scene}.log')) if alone \
            else contextlib.nullcontext():
        report, em_result, ablation = task.run(task.args, task.seed, task.folder,
                                               task.scene, task.make_parts, task.shape, text)
    return report, em_result, ablation, text.getvalue()


def _worker_threads() -> int:
    """Return how many tasks the Dask worker running this one runs at once (0: none)."""
    try:
        from distributed import get_worker
        worker = get_worker()
    except (ImportError, ValueError):  # not on a worker
        return 0
    state = getattr(worker, 'state', worker)
    return int(getattr(state, 'nthreads', getattr(worker, 'nthreads', 0)) or 0)


def run_scene_tasks(run, args, splits: dict, shape: dict, folders: dict):
    """
    Run every (scene, seed) of ``splits`` and ``args.seeds`` on the active engine.

    ``run`` is one (scene, seed) run (a module-level function), ``folders`` {seed: the
    seed's folder}. Returns {(scene, seed): (report, EM result, ablation, printed
    text)}, or None in this process (the caller then runs them in turn, printing as
    they go). ValueError naming the first run that failed.
    """
    engine = engines.active()
    if engine.in_process:
        return None
    tasks = [SceneTask(run, args, seed, folders[seed], scene, make_parts, shape)
             for seed in args.seeds for scene, make_parts in splits.items()]
    results = engine.run_all(run_scene, tasks, label='runs (scene, seed)')
    failed = [(task, result.error) for task, result in zip(tasks, results) if not result.ok]
    if failed:
        task, error = failed[0]
        raise ValueError(f'{len(failed)} of {len(tasks)} runs failed; {task.scene}, seed '
                         f'{task.seed}: {error}')
    return {(task.scene, task.seed): result.value for task, result in zip(tasks, results)}


FITTED_FOR = ('greedy', 'nms')  # the methods the finetunes are chosen for, together


EM_METHODS = ('greedy', 'nms', 'merge')  # each gets an EM head chosen for it alone


# Windows and agent type of the experiments' forecasters.
ETH_UCY_SHAPE = {'history': 8, 'future': 12, 'step_s': 0.4, 'agent_type': 2}


HIGHWAY_SHAPE = {'history': 20, 'future': 30, 'step_s': 0.1, 'agent_type': 1}


FINETUNED_SUFFIX = '+FT'


class UsageError(ValueError):
    """Command-line arguments that do not fit together."""


def read_tracks(paths, step_s: float) -> list:
    """Read ETH/UCY ``.txt`` files and generic CSV files into tracks."""
    tracks = []
    for path in paths:
        if path.endswith('.csv'):
            tracks += datasets.read_csv_tracks(path, step_s)
        else:
            tracks += datasets.read_eth_ucy(path, step_s)
    return tracks


def split_parts(eth_ucy: Optional[str] = None, scene: Optional[str] = None,
                tracks: Optional[list] = None, step_s: float = 0.4, split: str = 'time',
                seed: int = 0) -> dict:
    """Train/val/test tracks of an ETH/UCY split (``eth_ucy``, ``scene``) or track files."""
    if eth_ucy:
        if not scene:
            raise UsageError('--eth-ucy needs --scene')
        return datasets.eth_ucy_split(eth_ucy, scene)
    if not tracks:
        raise UsageError('give --tracks FILE... or --eth-ucy ROOT --scene NAME')
    return datasets.split_tracks(read_tracks(tracks, step_s), by=split, seed=seed)


def windows_of(tracks, config):
    """(history, future) arrays of every window of ``tracks``."""
    windows = datasets.make_windows(tracks, config.history_steps, config.future_steps)
    return windows.history, windows.future


def train_model(parts: dict, out_dir: str, history: int = 8, future: int = 12,
                step_s: float = 0.4, modes: int = 64, hidden: int = 256, agent_type: int = 2,
                epochs: int = 60, seed: int = 0, out=sys.stdout) -> dict:
    """Train a forecaster on ``parts`` (train, val), save it; return the training summary."""
    from wta_pruner.workbench.forecaster import ForecasterConfig, save_model, train_forecaster
    config = ForecasterConfig(history_steps=history, future_steps=future, step_s=step_s,
                              num_modes=modes, hidden=hidden, agent_type=agent_type)
    train_windows = windows_of(parts['train'], config)
    val_windows = windows_of(parts['val'], config)
    print(f'training {config.num_modes}-mode WTA forecaster on {len(train_windows[0])} '
          f'windows, validating on {len(val_windows[0])}', file=out)
    model, config, report = train_forecaster(train_windows, val_windows, config,
                                             epochs=epochs, seed=seed)
    summary = {
        'train_windows': int(len(train_windows[0])), 'val_windows': int(len(val_windows[0])),
        'epochs_run': report.epochs_run, 'best_epoch': report.best_epoch,
        'best_val_loss': float(min(report.val_loss)), 'alive_modes': report.alive_modes,
        'win_counts': report.win_counts, 'seconds': round(report.seconds, 1),
        'seed': seed,
    }
    save_model(model, out_dir, {'training': summary})
    print(f'{report.alive_modes} of {config.num_modes} modes win on validation; best epoch '
          f'{report.best_epoch} of {report.epochs_run}; {report.seconds:.0f} s; saved '
          f'{out_dir}', file=out)
    if report.warning:
        print(f'warning: {report.warning}', file=sys.stderr)
    return summary


def finetune_model(model, parts: dict, out_dir: str, methods, modes: int = 5,
                   nms_distance: float = 1.0, temperatures=(1.0, 3.0, 10.0),
                   em_hidden: int = 64, epochs: int = 10, seed: int = 0,
                   out=sys.stdout) -> dict:
    """Finetune ``model``'s EM head on ``parts`` for ``methods``; save; return the record."""
    from wta_pruner.workbench.finetune import finetune_for_selection
    from wta_pruner.workbench.forecaster import save_model
    train_windows = windows_of(parts['train'], model.config)
    val_windows = windows_of(parts['val'], model.config)
    print(f'finetuning the EM head of the {model.config.num_modes}-mode model on '
          f'{len(train_windows[0])} windows, choosing on {len(val_windows[0])}', file=out)
    tuned, record = finetune_for_selection(model, train_windows, val_windows, methods, modes,
                                           nms_distance, temperatures, em_hidden, epochs,
                                           seed)
    save_model(tuned, out_dir, {'finetune': record})
    print(format_candidates(record['candidates'], methods), file=out)
    print(f'chosen: {record["chosen"]}; saved {out_dir}', file=out)
    return record


def forecast_tracks(model_dir: str, tracks: list, out_path: str, out=sys.stdout,
                    model=None) -> dict:
    """Forecast ``tracks`` with the model of ``model_dir`` into a log; return its counts."""
    from wta_pruner.workbench.forecast_log import write_forecast_log
    from wta_pruner.workbench.forecaster import load_model
    model = load_model(model_dir) if model is None else model
    counts = write_forecast_log(out_path, model, tracks)
    print(f'wrote {out_path}: {counts["forecast_messages"]} forecast messages '
          f'({counts["agent_forecasts"]} agent forecasts, K={model.config.num_modes}) and '
          f'{counts["track_messages"]} track messages from {counts["scenes"]} scenes', file=out)
    return counts


def format_wta_reports(reports: dict) -> str:
    """One row per scene: oracle and M-mode minADE/minFDE, redundancy, mass near truth."""
    header = ['scene', 'agents', 'K=64 ADE/FDE']
    first = next(iter(reports.values()))
    m = first['modes_kept']
    header += [f'{name} M={m} ADE/FDE' for name in registry.names()]
    direct = 'direct' in first
    if direct:
        header.append(f'direct M={m} ADE/FDE')
    header += ['redundant <1m', 'mass <2m']
    lines = [header]
    for scene, report in reports.items():
        line = [scene, str(report['agents'])]
        for name in ('oracle',) + registry.names() + (('direct',) if direct else ()):
            line.append(f'{report[name]["min_ade"]:.2f}/{report[name]["min_fde"]:.2f}')
        line += [f'{report["redundant_modes_within_1m"]:.1f}',
                 f'{report["weight_mass_within_2m_of_truth"]:.3f}']
        lines.append(line)
    text = [format_table(lines[0], lines[1:])]
    note = (f'NMS threshold {first["nms_distance_m"]:g} m (also seeds merge); redundant: '
            'modes ending within 1 m of a higher-weighted mode (of 64); mass: weight of the '
            'modes ending within 2 m of the true final point.')
    if direct:
        note += f' direct: the same network trained for {m} modes.'
    text.append(note)
    return '\n'.join(text)


def write_json(path: str, data, out=sys.stdout) -> None:
    """Write ``data`` as indented JSON (numpy values as numbers) and say where."""
    from wta_pruner.pruner.checkpoint import json_ready
    with open(path, 'w', encoding='utf-8') as stream:
        json.dump(json_ready(data), stream, indent=2)
    print(f'wrote {path}', file=out)


def seed_folder(root: str, seed: int) -> str:
    """Return where one seed's models, logs and JSON go: seed 0 in ``root`` itself."""
    return root if seed == 0 else os.path.join(root, f'seed_{seed}')


def eth_ucy_experiment(args, out=sys.stdout) -> dict:
    """
    Run :func:`eth_ucy_seed` for every seed of ``args.seeds``; with more than one, the spread.

    Returns {seed: (wta reports, EM results)}.
    """
    splits = {scene: (lambda scene=scene: datasets.eth_ucy_split(args.data, scene))
              for scene in args.scenes}
    return run_seeds(args, splits, ETH_UCY_SHAPE, out)


def highway_experiment(args, out=sys.stdout) -> dict:
    """Run the experiment on synthetic highway vehicles (:mod:`.highway`), split by time."""
    from wta_pruner.workbench.highway import highway_tracks
    splits = {'highway': lambda: datasets.split_tracks(
        highway_tracks(seed=args.data_seed, duration_s=args.duration), by='time')}
    return run_seeds(args, splits, HIGHWAY_SHAPE, out)


def run_seeds(args, splits: dict, shape: dict, out=sys.stdout) -> dict:
    """
    Run :func:`eth_ucy_seed` for every seed; with more than one, print the spread.

    The (scene, seed) runs are independent tasks on the engine ``--workers`` or
    ``--scheduler`` ask for (:func:`wta_pruner.workbench.experiments.run_scene_tasks`),
    each training on one thread: C cores run C of them at once, with the results of
    running them in turn.
    """
    from wta_pruner.workbench.engine import engine_for, using
    from wta_pruner.workbench.experiments import run_scene_tasks
    with using(engine_for(args, len(splits) * len(args.seeds), min_tasks=2)):
        done = run_scene_tasks(eth_ucy_scene, args, splits, shape,
                               {seed: seed_folder(args.out, seed) for seed in args.seeds})
    runs = {seed: eth_ucy_seed(args, seed, seed_folder(args.out, seed), out, splits, shape,
                               done=done) for seed in args.seeds}
    if len(runs) > 1:  # from the saved files: EM results and ablations of earlier runs too
        reports, em_results, ablations = saved_seed_results(args.out, args.seeds)
        write_seed_spread(args.out, reports, em_results, out, ablations)
    return runs


# The columns the spread over seeds reports beside brier-minFDE (seed_spread.json).
SPREAD_METRICS = ('min_fde', 'miss', 'nll', 'ece', 'mass_within')


def write_seed_spread(root: str, reports: dict, em_results: dict, out=sys.stdout,
                      ablations: Optional[dict] = None) -> dict:
    """
    Print and save (``root``/seed_spread.json) the spread over seeds of saved results.

    ``reports`` and ``em_results`` are {seed: wta_failure.json / em_results.json}: the
    WTA failure's minFDE, brier-minFDE per scene, and the other metrics'
    (:data:`SPREAD_METRICS`) spread of the mean over scenes. ``ablations``, when every
    seed has one, is {seed: ablation.json}: the spread of its scene averages.
    """
    with_em = all(em_results.values())
    summary = {'seeds': list(reports), 'wta_failure': scoring.seed_spread_wta(reports),
               'em': scoring.seed_spread(em_results) if with_em else None,
               'em_metrics': {key: {method: cells['average'] for method, cells in
                                    scoring.seed_spread(em_results, key).items()}
                              for key in SPREAD_METRICS} if with_em else None,
               'ablation': scoring.ablation_spread(
                   {seed: ablation['average'] for seed, ablation in ablations.items()})
               if ablations and all(ablations.values()) else None}
    print(f'\n== spread over seeds {", ".join(map(str, reports))}', file=out)
    print(format_seed_spread(summary), file=out)
    if summary['ablation']:
        print(f'\n== ablation, mean [min, max] over seeds {", ".join(map(str, reports))}',
              file=out)
        print(format_ablation_spread(summary['ablation']), file=out)
    write_json(os.path.join(root, 'seed_spread.json'), summary, out)
    return summary


def saved_seed_results(root: str, seeds) -> tuple:
    """
    Read each seed's wta_failure.json, em_results.json and ablation.json under ``root``.

    Returns three {seed: contents} maps; a missing EM or ablation file reads as {}.
    """
    reports, em_results, ablations = {}, {}, {}
    for seed in seeds:
        folder = seed_folder(root, seed)
        with open(os.path.join(folder, 'wta_failure.json'), encoding='utf-8') as stream:
            reports[seed] = json.load(stream)
        for name, saved in (('em_results.json', em_results), ('ablation.json', ablations)):
            path = os.path.join(folder, name)
            saved[seed] = {}
            if os.path.isfile(path):
                with open(path, encoding='utf-8') as stream:
                    saved[seed] = json.load(stream)
    return reports, em_results, ablations


def eth_ucy_seed(args, seed: int, folder: str, out=sys.stdout, splits=None,
                 shape=None, done=None) -> tuple:
    """
    Train, forecast and report every split (``splits``: scene -> parts maker) for one seed.

    Per scene (:func:`eth_ucy_scene`), or taken from ``done`` {(scene, seed): (report, EM
    result, ablation, printed text)} where the scene ran as a task; then the tables and
    JSON of the seed.
    """
    reports = {}
    em_results = {}
    ablations = {}
    for scene, make_parts in splits.items():
        if done is not None and (scene, seed) in done:
            report, em_result, ablation, text = done[scene, seed]
            out.write(text)
        else:
            report, em_result, ablation = eth_ucy_scene(args, seed, folder, scene, make_parts,
                                                        shape, out)
        reports[scene] = report
        if em_result is not None:
            em_results[scene] = em_result
        if ablation is not None:
            ablations[scene] = ablation
    print(format_wta_reports(reports), file=out)
    write_json(os.path.join(folder, 'wta_failure.json'), reports, out)
    if em_results:
        from wta_pruner.workbench.log_commands import format_evaluation
        for scene, result in em_results.items():
            print(f'\n== {scene}, seed {seed}', file=out)
            print(format_evaluation(result), file=out)
        print(f'\n== average over scenes, seed {seed}', file=out)
        print(format_scene_average(em_results), file=out)
        write_json(os.path.join(folder, 'em_results.json'), em_results, out)
    if ablations:
        average = scoring.average_ablation(ablations)
        print(f'\n== ablation, average over {len(ablations)} scenes, seed {seed}', file=out)
        print(format_ablation(average, args.modes), file=out)
        write_json(os.path.join(folder, 'ablation.json'),
                   {'by_scene': ablations, 'average': average}, out)
    return reports, em_results


def eth_ucy_scene(args, seed: int, folder: str, scene: str, make_parts, shape=None,
                  out=sys.stdout) -> tuple:
    """
    Train, forecast and report one split for one seed; return (report, EM result, ablation).

    The 64-mode WTA model and the paper's reference row, the same network trained
    directly for M modes, both on the split's train part with early stopping on its val
    part, then forecasting the test scene; with EM, the head fitted on the val part's
    forecasts. Trained models and logs in ``folder`` are reused. EM result and ablation
    are None when not asked for.
    """
    shape = shape or ETH_UCY_SHAPE
    scene_dir = os.path.join(folder, scene)
    parts = make_parts()
    logs = {}
    for name, modes in (('wta', 64), ('direct', args.modes)):
        model_dir = os.path.join(scene_dir, f'model_{name}')
        log = os.path.join(scene_dir, f'test_forecasts_{name}.mcap')
        if not os.path.isfile(os.path.join(model_dir, 'config.json')) or args.retrain:
            print(f'== {scene}, seed {seed}: training the {modes}-mode model', file=out)
            train_model(parts, model_dir, modes=modes, hidden=args.hidden,
                        epochs=args.epochs, seed=seed, out=out, **shape)
        if not os.path.isfile(log) or args.retrain:
            forecast_tracks(model_dir, parts['test'], log, out)
        logs[name] = log
    report = wta_report_of_logs([logs['wta']], args.modes, args.nms_distance)
    direct = wta_report_of_logs([logs['direct']], args.modes, args.nms_distance)
    report['direct'] = direct['oracle']
    em_result = ablation = None
    if args.em:
        em_result = em_experiment(args, parts, scene_dir, logs, seed, out)
    if args.ablation:
        ablation = ablation_experiment(args, scene_dir, logs, seed, out)
        print(f'\n== ablation, {scene}, seed {seed}', file=out)
        print(format_ablation(ablation, args.modes), file=out)
    return report, em_result, ablation


def _saved_head(head_dir: str):
    """Return the head saved earlier in ``head_dir``, or None if none this build reads."""
    from wta_pruner.pruner.em_head import HeadError, load_head
    try:
        return load_head(head_dir)
    except HeadError:
        return None


def em_experiment(args, parts: dict, scene_dir: str, logs: dict, seed: int, out) -> dict:
    """
    Fit an EM head per method on held-out forecasts of the split's val part; evaluate.

    The forecaster trained on the train part only (early stopping on val), so its
    forecasts of the val part are forecasts it did not train on. Each method of
    :data:`EM_METHODS` gets the head ``fit-em --methods <method>`` chooses for it (as a
    user serving that method would fit it), and its +EM row is that head's. The result
    has ``chosen``: the candidate each method's fit kept.
    """
    from wta_pruner.workbench.log_commands import evaluate_logs
    from wta_pruner.workbench.log_commands import fit_em_logs
    from wta_pruner.pruner.em_head import load_head
    val_log = os.path.join(scene_dir, 'val_forecasts_wta.mcap')
    if not os.path.isfile(val_log) or args.retrain:
        forecast_tracks(os.path.join(scene_dir, 'model_wta'), parts['val'], val_log, out)
    result = evaluate_logs([logs['wta']], direct_paths=[logs['direct']],
                           num_modes=args.modes, nms_distance=args.nms_distance)
    em_rows = []
    result['chosen'] = {}
    for method in EM_METHODS:
        head_dir = os.path.join(scene_dir, f'em_head_{method}')
        head = None if args.retrain else _saved_head(head_dir)
        if head is None:
            fit_em_logs([val_log], head_dir, modes=args.modes, nms_distance=args.nms_distance,
                        sigma=1.0, temperatures=list(args.temperatures), val_fraction=0.2,
                        hidden=64, epochs=30, seed=seed, out=out, methods=[method])
            head = load_head(head_dir)
        with_head = evaluate_logs([logs['wta']], head=head, num_modes=args.modes,
                                  nms_distance=args.nms_distance, methods=[method])
        em_rows += [row for row in with_head['rows']
                    if row['method'].endswith(scoring.EM_SUFFIX)]
        result['chosen'][method] = head.config.training.get('chosen')
        # What the fit saw on validation (no head, the head, as served) and its calibration.
        result.setdefault('validation', {})[method] = head.config.training.get(
            'validation', {}).get(method)
    direct = [row for row in result['rows'] if row['method'].startswith('direct')]
    result['rows'] = [row for row in result['rows'] if row not in direct] + em_rows + direct
    if args.finetune:
        # The paper's own EM step beside the node's: finetuned inside the forecaster on
        # the train part, chosen on val, forecasting the same test scene.
        from wta_pruner.workbench.forecaster import load_model
        tuned_dir = os.path.join(scene_dir, 'model_wta_finetuned')
        tuned_log = os.path.join(scene_dir, 'test_forecasts_wta_finetuned.mcap')
        if not os.path.isfile(os.path.join(tuned_dir, 'config.json')) or args.retrain:
            finetune_model(load_model(os.path.join(scene_dir, 'model_wta')), parts, tuned_dir,
                           methods=FITTED_FOR, modes=args.modes,
                           nms_distance=args.nms_distance, seed=seed, out=out)
        if not os.path.isfile(tuned_log) or args.retrain:
            forecast_tracks(tuned_dir, parts['test'], tuned_log, out)
        tuned = evaluate_logs([tuned_log], num_modes=args.modes,
                              nms_distance=args.nms_distance)
        direct = [row for row in result['rows'] if row['method'].startswith('direct')]
        result['rows'] = [row for row in result['rows'] if row not in direct] + [
            dict(row, method=row['method'] + FINETUNED_SUFFIX) for row in tuned['rows']
        ] + direct
    return result


# The ablation's feature sets: format 1's inputs, each other group added to them, all of
# them, and all but the set features. agent_type is left out: one type in each dataset.
ABLATION_FEATURE_SETS = (
    'trajectory+weight+density', 'trajectory+weight+density+set',
    'trajectory+weight+density+uncertainty', 'trajectory+weight+density+motion',
    'all', 'trajectory+weight+density+uncertainty+motion+agent_type')


ABLATION_METRICS = ('brier_min_fde', 'min_fde', 'miss', 'nll', 'ece', 'mass_within')


def ablation_experiment(args, scene_dir: str, logs: dict, seed: int, out) -> dict:
    """
    Fit one head per feature set and per E-step temperature; score each on the test log.

    Each feature set's head is the best of the temperature grid by the validation NLL of
    the NMS top-M (no identity candidate: the ablation shows what the features do, not
    what the guard keeps). With all features, each temperature's head is a row too: the
    targets. Returns {row label: {method: {metric: mean}}} for the +EM rows and the
    methods without a head (row label 'no head').
    """
    from wta_pruner.workbench.log_commands import evaluate_logs
    from wta_pruner.pruner.em_head import HeadConfig, save_head
    from wta_pruner.workbench.log_truth import logs_with_truth
    from wta_pruner.workbench.em_fit import (feature_set_label, fit_head, head_data,
                                             parse_feature_set, split_by_track)
    data, _ = head_data(logs_with_truth([os.path.join(scene_dir, 'val_forecasts_wta.mcap')]))
    train, val = split_by_track(data, 0.2, seed)
    config = HeadConfig(num_modes=data.probabilities.shape[1],
                        num_steps=data.positions.shape[2], step_s=data.step_s, hidden=64)
    heads = {}
    for text in ABLATION_FEATURE_SETS:
        groups = parse_feature_set(text)
        label = feature_set_label(groups)
        temperatures = list(args.temperatures)
        fitted = {}
        for temperature in temperatures:
            head, report = fit_head(train, val, replace(config, feature_groups=groups),
                                    temperatures=[temperature], epochs=30, seed=seed,
                                    selection_modes=args.modes, nms_distance=args.nms_distance,
                                    progress=None)
            fitted[temperature] = (report.val_nll_after, head)
        best = min(fitted, key=lambda t: fitted[t][0])  # ties to the lower temperature
        heads[label] = fitted[best][1]
        print(f'ablation {label}: temperature {best:g} chosen on validation', file=out)
        if groups == parse_feature_set('all'):
            heads.update({f'all, temperature {t:g} only': fitted[t][1] for t in temperatures})
    results = {}
    for label, head in heads.items():
        folder = os.path.join(scene_dir, 'ablation', label.replace(' ', '_').replace(',', ''))
        save_head(head, folder)
        result = evaluate_logs([logs['wta']], head=folder, num_modes=args.modes,
                               nms_distance=args.nms_distance, methods=list(FITTED_FOR))
        rows = {row['method']: {key: row[key]['mean'] for key in ABLATION_METRICS}
                for row in result['rows']}
        results.setdefault('no head', {m: v for m, v in rows.items()
                                       if not m.endswith(scoring.EM_SUFFIX)})
        results[label] = {m: v for m, v in rows.items() if m.endswith(scoring.EM_SUFFIX)}
    return results


# The ablation's columns per method: (metric, title, format).
ABLATION_COLUMNS = (('brier_min_fde', 'brier', '.3f'), ('miss', 'miss', '.3f'),
                    ('ece', 'ECE', '.3f'), ('nll', 'NLL', '.1f'))


def format_ablation(results: dict, modes: int) -> str:
    """Format one seed's ablation: per head, brier-minFDE_M, miss rate, ECE per method."""
    return (f'brier-minFDE_{modes}, miss rate and ECE of the kept modes, by head\n'
            + _ablation_table(results, ('brier_min_fde', 'miss', 'ece')))


def format_ablation_spread(spread: dict) -> str:
    """Format the ablation over seeds: brier-minFDE mean [min, max]; miss, ECE, NLL means."""
    return _ablation_table(spread, ('brier_min_fde', 'miss', 'ece', 'nll'))


def _ablation_table(results: dict, metrics) -> str:
    """
    Lay out {label: {method: {metric: cell}}}: a row per head, the ``metrics`` per method.

    A cell is a number (one seed) or a spread {mean, min, max} (seeds), whose
    brier-minFDE shows its range; a cell missing shows as '-'.
    """
    columns = [column for column in ABLATION_COLUMNS if column[0] in metrics]
    methods = list(results['no head'])
    header = ['head'] + [f'{m} {title}' for m in methods for _, title, _ in columns]
    lines = []
    for label, rows in results.items():
        line = [label]
        for method in methods:
            cells = rows.get(method if label == 'no head' else method + scoring.EM_SUFFIX, {})
            for metric, _, spec in columns:
                value = cells.get(metric)
                if value is None:
                    line.append('-')
                elif not isinstance(value, dict):
                    line.append(f'{value:{spec}}')
                elif metric == 'brier_min_fde':
                    line.append(f'{value["mean"]:{spec}} [{value["min"]:{spec}}, '
                                f'{value["max"]:{spec}}]')
                else:
                    line.append(f'{value["mean"]:{spec}}')
        lines.append(line)
    return format_table(header, lines)


def format_seed_spread(summary: dict) -> str:
    """Format the spread over seeds: mean [min, max] over seeds, and the bootstrap CI."""
    seeds = len(summary['seeds'])
    text = []
    wta = summary['wta_failure']
    methods = list(next(iter(wta.values())))
    rows = []
    for scene, by_method in wta.items():
        rows.append([scene] + [
            f'{by_method[m]["min_fde"]["mean"]:.2f} [{by_method[m]["min_fde"]["min"]:.2f}, '
            f'{by_method[m]["min_fde"]["max"]:.2f}]' for m in methods])
    text.append(f'minFDE at M (K=64 for the oracle), mean [min, max] over {seeds} seeds')
    text.append(format_table(['scene'] + methods, rows))
    em = summary.get('em')
    if em:
        scenes = list(next(iter(em.values())))
        rows = []
        for method, by_scene in em.items():
            rows.append([method] + [
                f'{c["mean"]:.3f} [{c["min"]:.3f}, {c["max"]:.3f}] +-{c["ci_half_width"]:.2f}'
                for c in (by_scene[scene] for scene in scenes)])
        text.append('')
        text.append(f'brier-minFDE_M: mean [min, max] over {seeds} seeds of forecaster and head '
                    '+- the mean half-width of the per-seed 95 % bootstrap CI over tracks; '
                    '"average" is the mean over scenes')
        text.append(format_table(['method'] + scenes, rows))
    metrics = summary.get('em_metrics')
    if metrics:
        methods = list(next(iter(metrics.values())))
        text.append('')
        text.append(f'mean over scenes, then mean [min, max] over {seeds} seeds')
        text.append(format_table(['method'] + list(metrics), [
            [method] + [f'{metrics[key][method]["mean"]:.3f} [{metrics[key][method]["min"]:.3f}, '
                        f'{metrics[key][method]["max"]:.3f}]' for key in metrics]
            for method in methods]))
    return '\n'.join(text)


def format_scene_average(results: dict) -> str:
    """Average each row's column means over scenes (the ETH/UCY convention)."""
    from wta_pruner.workbench.evaluation import TABLE_COLUMNS
    first = next(iter(results.values()))
    methods = [row['method'] for row in first['rows']]
    m = first['settings']['num_modes']
    header = ['method'] + [title.format(m=m) for _, title in TABLE_COLUMNS]
    lines = [header]
    for index, method in enumerate(methods):
        line = [method]
        for key, _ in TABLE_COLUMNS:
            values = [result['rows'][index][key]['mean'] for result in results.values()
                      if len(result['rows']) > index]
            line.append(f'{np.nanmean(values):.3f}')
        lines.append(line)
    text = [format_table(lines[0], lines[1:])]
    text.append(f'mean over {len(results)} scenes ({", ".join(results)}) of the per-scene means')
    return '\n'.join(text)
