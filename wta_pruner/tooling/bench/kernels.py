"""The kernel part: batched selection and rescoring against the per-agent references."""

import tempfile
import time
from typing import Optional

import numpy as np

from wta_pruner.pruner.methods import select
from wta_pruner.tooling.bench.reference import reference_select
from wta_pruner.tooling.bench.settings import (AGGREGATE, KERNELS, MERGE, MERGE_ITERATIONS,
                                               NMS_DISTANCE_M, NUM_INPUT, NUM_KEPT, STEP_S)
from wta_pruner.tooling.synthetic import synthetic_forecasts


def _time_once(function) -> float:
    started = time.perf_counter()
    function()
    return time.perf_counter() - started


def _interleaved(functions: dict, repeats: int, min_seconds: float, burst: int = 0) -> dict:
    """
    Time each function in turn, ``repeats`` rounds at least; median seconds of each.

    ``burst`` 0: one call per function per round, so each runs after the others have
    used the caches and the allocator (as a kernel in the node runs after decoding).
    ``burst`` n: per round and function, one untimed call, then n timed ones in a row,
    each on what the previous left warm (as timeit measures).
    """
    times = {name: [] for name in functions}
    started = time.perf_counter()
    rounds = 0
    while rounds < repeats or (time.perf_counter() - started < min_seconds and rounds < 200):
        for name, function in functions.items():
            if burst:
                function()
            times[name] += [_time_once(function) for _ in range(max(burst, 1))]
        rounds += 1
    return {name: float(np.median(values)) for name, values in times.items()} | {
        'repeats': rounds}


def _copy_floor(arrays: list):
    targets = [np.empty_like(a) for a in arrays]

    def copy():
        for target, source in zip(targets, arrays):
            np.copyto(target, source)
    return copy


def _agree(batched, reference) -> bool:
    """Return true when a batched selection equals the per-agent one (float32 tolerance)."""
    positions, probabilities, covariances = reference
    return bool(np.allclose(batched.probabilities, probabilities, atol=1e-6)
                and np.allclose(batched.positions, positions, atol=1e-3)
                and np.allclose(batched.covariances, covariances, atol=1e-3))


def make_head(folder: str, num_steps: int, hidden: int = 64, seed: int = 0):
    """
    Build an EM head for K = 64, ``num_steps`` and ``hidden`` with random weights; save it.

    Random, not trained: what it costs does not depend on the values (no torch here).
    """
    from wta_pruner.pruner.em_head import EmHead, HeadConfig, save_head, weight_shapes
    config = HeadConfig(num_modes=NUM_INPUT, num_steps=num_steps, step_s=STEP_S,
                        hidden=hidden)
    rng = np.random.default_rng(seed)
    head = EmHead(config, {name: rng.normal(0.0, 0.1, shape).astype(np.float32)
                           for name, shape in weight_shapes(config).items()})
    save_head(head, folder)
    return head


def load_mtr_nms(path: str):
    """Return ``batch_nms`` of MTR's motion_utils.py at ``path`` (run from there, not copied)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location('mtr_motion_utils', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.batch_nms


def bench_kernels(agent_counts, step_counts, repeats: int, min_seconds: float, seed: int,
                  log, em_hidden: int = 64, mtr_path: Optional[str] = None) -> list:
    """
    Time the kernels against their per-agent references and a copy of the same bytes.

    With ``mtr_path`` (MTR's motion_utils.py), also MTR's ``batch_nms`` on the same
    forecasts (x, y, sigma_x, sigma_y, rho per step; torch, one thread), as the row
    ``mtr_nms``, checked to pick the modes our NMS picks.
    """
    from wta_pruner.pruner.em_head import rescore
    kernels = KERNELS + (('mtr_nms',) if mtr_path else ())
    mtr_nms = load_mtr_nms(mtr_path) if mtr_path else None
    rows = []
    for num_steps in step_counts:
        with tempfile.TemporaryDirectory() as folder:
            head = make_head(folder, num_steps, em_hidden)
        for num_agents in agent_counts:
            rng = np.random.default_rng(seed + 1000 * num_steps + num_agents)
            positions, probabilities, covariances, current, headings = synthetic_forecasts(
                rng, num_agents, num_steps=num_steps)
            floor = _copy_floor([positions, probabilities, covariances])
            for kernel in kernels:
                if kernel == 'mtr_nms':
                    import torch
                    torch.set_num_threads(1)
                    trajectories = torch.from_numpy(np.ascontiguousarray(np.concatenate(
                        [positions, covariances], axis=-1), dtype=np.float32))
                    scores = torch.from_numpy(np.ascontiguousarray(
                        probabilities / probabilities.sum(axis=1, keepdims=True),
                        dtype=np.float32))

                    def batched():
                        return mtr_nms(trajectories, scores, NMS_DISTANCE_M, NUM_KEPT)

                    def per_agent():
                        return reference_select(positions, probabilities, covariances, 'nms')
                    ours = select(positions, probabilities, covariances, method='nms',
                                  num_modes=NUM_KEPT, nms_distance=NMS_DISTANCE_M)
                    agree = bool(np.array_equal(np.sort(batched()[2].numpy(), axis=1),
                                                np.sort(ours.source_indices, axis=1)))
                elif kernel == 'em':
                    def batched():
                        return rescore(head, positions, probabilities, current, headings,
                                       covariances)

                    def per_agent():
                        return [rescore(head, positions[i:i + 1], probabilities[i:i + 1],
                                        current[i:i + 1], headings[i:i + 1],
                                        covariances[i:i + 1])
                                for i in range(num_agents)]
                    agree = bool(np.allclose(batched(), np.concatenate(per_agent()),
                                             atol=1e-6))
                else:
                    method, _, passes = kernel.partition('/')

                    def batched(method=method, passes=passes or 'numpy'):
                        return select(positions, probabilities, covariances, method=method,
                                      num_modes=NUM_KEPT, nms_distance=NMS_DISTANCE_M,
                                      merge_max_iterations=MERGE_ITERATIONS,
                                      merge_kernels=passes)

                    def per_agent(method=method):
                        return reference_select(positions, probabilities, covariances, method)
                    agree = _agree(batched(), per_agent())
                iterations = (batched().iterations if kernel.startswith((MERGE, AGGREGATE))
                              else None)
                timed = _interleaved({'batched': batched, 'per_agent': per_agent,
                                      'floor': floor}, repeats, min_seconds)
                warm = _interleaved({'batched': batched, 'per_agent': per_agent},
                                    repeats, min_seconds, burst=3)
                row = {'kernel': kernel, 'num_agents': num_agents, 'num_steps': num_steps,
                       'batched_ms': 1e3 * timed['batched'],
                       'per_agent_ms': 1e3 * timed['per_agent'],
                       'copy_floor_ms': 1e3 * timed['floor'],
                       'speedup': timed['per_agent'] / timed['batched'],
                       'over_floor': timed['batched'] / timed['floor'],
                       'repeats': timed['repeats'], 'same_result': agree,
                       'batched_warm_ms': 1e3 * warm['batched'],
                       'per_agent_warm_ms': 1e3 * warm['per_agent'],
                       'speedup_warm': warm['per_agent'] / warm['batched'],
                       'merge_iterations': iterations}
                rows.append(row)
                log(f'  {kernel:>6} T={num_steps:<3d} N={num_agents:<4d} '
                    f'{row["batched_ms"]:9.3f} ms  per-agent {row["per_agent_ms"]:9.3f} ms  '
                    f'x{row["speedup"]:.1f} (warm x{row["speedup_warm"]:.1f})')
    return rows
