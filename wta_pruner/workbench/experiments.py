"""
The experiments' (scene, seed) runs as tasks on the engine.

``eth-ucy`` and ``highway`` train, forecast and score each split for each seed (the
command's ``run_scene``, ``eth_ucy_scene``); the runs share nothing but files in their
own folders, so each is one task. Each trains on one thread
(:mod:`wta_pruner.workbench.reproducible`) with the settings the command pinned, which
the workers inherit, so a run gives the same models and numbers on a worker as in turn
in one process; a machine with C cores runs C of them at once.
"""

from dataclasses import dataclass
import io

from wta_pruner.workbench import engine as engines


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


def run_scene(task: SceneTask) -> tuple:
    """Run one (scene, seed) (a task: runs on a worker); return its results and text."""
    from wta_pruner.workbench.reproducible import pin_math_libraries
    pin_math_libraries()  # as the command did before torch first computes
    text = io.StringIO()
    report, em_result, ablation = task.run(task.args, task.seed, task.folder, task.scene,
                                           task.make_parts, task.shape, text)
    return report, em_result, ablation, text.getvalue()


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
