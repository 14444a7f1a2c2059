"""Training gives the same weights for a seed whatever runs beside it (subprocesses)."""

import contextlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig

pytestmark = pytest.mark.slow  # training

BUSY = 'while True: pass'
ALLOCATES = ('import numpy as np\nwhile True:\n    block = np.ones(2 ** 28)\n'
             '    block[::4096] = 2.0\n    del block')  # 2 GB, touched, freed


@contextlib.contextmanager
def beside(*programs):
    """Run ``programs`` (Python source) in processes of their own for the duration."""
    processes = [subprocess.Popen([sys.executable, '-c', program]) for program in programs]
    try:
        yield
    finally:
        for process in processes:
            process.kill()
            process.wait()


CONDITIONS = {
    'alone': ((), {}),
    'beside two busy processes': ((BUSY, BUSY), {}),
    'beside one allocating and freeing 2 GB': ((ALLOCATES,), {}),
    'another environment and thread settings': ((), {
        'OMP_NUM_THREADS': '2', 'MKL_NUM_THREADS': '2', 'MKL_DYNAMIC': 'TRUE',
        'MKL_CBWR': 'COMPATIBLE', 'PADDING': 'x' * 100_000}),
    'OMP_NUM_THREADS=1': ((), {'OMP_NUM_THREADS': '1'}),
}


def tracks_csv(path):
    """Pedestrian-like tracks at 0.4 s: walk on, or turn left or right."""
    rng = np.random.default_rng(0)
    rows = ['t,agent_id,x,y']
    for agent in range(60):
        start = rng.uniform(0, 20)
        heading = rng.uniform(-np.pi, np.pi)
        turn = rng.choice([-0.25, 0.0, 0.25])
        xy = rng.uniform(-20, 20, 2)
        for step in range(30):
            heading += turn if step > 10 else 0.0
            xy = xy + 0.5 * np.array([np.cos(heading), np.sin(heading)])
            rows.append(f'{start + 0.4 * step:.1f},p{agent},{xy[0]:.3f},{xy[1]:.3f}')
    path.write_text('\n'.join(rows) + '\n')


# The commands of one condition in one process, one after the other, as `wta_pruner`
# runs each: a process start (torch and all, seconds) per condition, not per command.
COMMANDS = """
import json, sys
from wta_pruner.cli.main import main
for argv in json.loads(sys.argv[1]):
    status = main(argv)
    if status:
        sys.exit(status)
"""


def run(commands, environment):
    env = dict(os.environ, **environment)
    result = subprocess.run([sys.executable, '-c', COMMANDS, json.dumps(commands)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]


def weights_hash(folder, config_file):
    return json.loads((folder / config_file).read_text())['weights_sha256']


def train_forecaster(model, seed):
    """Return the ``wta_pruner`` arguments that train a small forecaster into ``model``."""
    return ['train-forecaster', '--tracks', str(model.parent / 'tracks.csv'),
            '--out', str(model), '--split', 'agent', '--history', '8', '--future', '12',
            '--step', '0.4', '--modes', '16', '--hidden', '64', '--epochs', '3',
            '--seed', str(seed)]


def test_forecaster_and_head_training_are_bitwise_reproducible(tmp_path):
    tracks_csv(tmp_path / 'tracks.csv')
    log = str(tmp_path / 'sim.mcap')
    write_simulated_log(log, SimulationConfig(seed=3, duration_s=12.0))
    hashes = {}
    for name, (companions, environment) in CONDITIONS.items():
        model, head = tmp_path / f'model {name}', tmp_path / f'head {name}'
        commands = [train_forecaster(model, 0),
                    # A trained head, not the identity the guard falls back to on a log
                    # this short: chosen by brier-minFDE for NMS, where both candidates
                    # beat no head.
                    ['fit-em', log, '--out', str(head), '--epochs', '4',
                     '--temperatures', '1', '3', '--targets', 'posterior', '--methods', 'nms',
                     '--objective', 'brier_min_fde', '--seed', '0', '--folds', '1']]
        if name == 'alone':  # and the seed matters: another seed, another model
            commands.append(train_forecaster(tmp_path / 'model seed 1', 1))
        with beside(*companions):
            run(commands, environment)
        training = json.loads((head / 'head.json').read_text())['config']['training']
        assert training['chosen'] != 'identity', training['chosen']
        hashes[name] = (weights_hash(model, 'config.json'), weights_hash(head, 'head.json'))
    assert len(set(hashes.values())) == 1, hashes
    assert weights_hash(tmp_path / 'model seed 1', 'config.json') != hashes['alone'][0]


def test_training_restores_the_thread_settings_of_the_process():
    import torch
    from wta_pruner.workbench.reproducible import deterministic_training, TRAINING_THREADS
    threads = torch.get_num_threads()
    with deterministic_training(seed=0):
        assert torch.get_num_threads() == TRAINING_THREADS
        assert torch.are_deterministic_algorithms_enabled()
    assert torch.get_num_threads() == threads
    assert not torch.are_deterministic_algorithms_enabled()
