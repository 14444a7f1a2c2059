"""
The selection methods: one registry, read by everything that names a method.

A :class:`Method` is the one definition of a selection method: its name (the node's
``selection`` value and the output's ``selection`` text), its row label in evaluations,
its description, the function that runs it, what the latency budget measures for it,
and where it sits in the budget's fallback chain. The node's parameter check, the
budget planner, the command line's choices, the evaluation rows and the benchmark all
read :func:`methods`; :func:`register` adds one.

:func:`select` is the one entry point: every agent's K modes to M with a named method.
"""

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from wta_pruner.pruner.selection import (aggregate_selection, greedy_selection, keep_modes,
                                         merge_selection, nms_selection, NUMPY_KERNELS,
                                         order_by_probability, prepare_inputs, Selection,
                                         SelectionSettings)

GREEDY = 'greedy'
NMS = 'nms'
MERGE = 'merge'
AGGREGATE = 'aggregate'
AUTO = 'auto'  # a selection value, not a method: the best method that fits the budget

# Stages of the budget's cost model that belong to methods. A merge is its NMS seeds,
# iterations, and a tail: from the last deadline check to the merged output (at most
# one partial iteration, the check that found convergence, and the averaging).
STAGE_GREEDY = 'greedy'
STAGE_NMS = 'nms'
STAGE_MERGE_ITERATION = 'merge_iteration'
STAGE_MERGE_TAIL = 'merge_tail'
STAGE_AGGREGATE_SEEDS = 'aggregate_seeds'
STAGE_AGGREGATE_ITERATION = 'aggregate_iteration'
STAGE_AGGREGATE_TAIL = 'aggregate_tail'

# (positions, probabilities, covariances, num_modes, settings, should_stop) -> Selection,
# called with checked inputs and K > M.
Run = Callable[..., Selection]


@dataclass(frozen=True)
class Method:
    """
    One selection method.

    ``cost_stages``: the cost-model stages whose predictions sum to its cost. For an
    ``anytime`` method (it takes ``should_stop`` and stops between iterations) they are
    (seeds, one iteration, tail), measured by a
    :class:`~wta_pruner.pruner.budget.MergeMonitor`; otherwise one stage, the whole run.
    ``rank``: the budget falls back from higher to lower ranks (auto asks for the
    highest). ``in_chain`` false: neither auto nor another method's fallback picks it;
    requested itself, it falls back down the chain of the methods ranked below it.
    ``details(settings, iterations)``: what the output's ``selection`` text shows in
    brackets. ``seeded``: seeded at the NMS distance (an evaluation can change it).
    """

    name: str
    label: str
    description: str
    run: Run
    cost_stages: Tuple[str, ...]
    rank: int
    anytime: bool = False
    seeded: bool = False
    in_chain: bool = True
    details: Callable[[SelectionSettings, int], List[str]] = lambda settings, iterations: []


_REGISTRY: Dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add ``method`` to the registry (ValueError if its name is taken); return it."""
    if method.name in _REGISTRY or method.name == AUTO:
        raise ValueError(f'a selection method {method.name!r} is already registered')
    if not method.cost_stages or (method.anytime and len(method.cost_stages) != 3):
        raise ValueError(f'{method.name}: cost_stages must name one stage, or three '
                         '(seeds, iteration, tail) for an anytime method')
    _REGISTRY[method.name] = method
    return method


def unregister(name: str) -> None:
    """Remove a registered method (for tests that register their own)."""
    _REGISTRY.pop(name, None)


def methods() -> Tuple[Method, ...]:
    """Return every registered method, in registration order."""
    return tuple(_REGISTRY.values())


def names() -> Tuple[str, ...]:
    """Return the registered methods' names, in registration order."""
    return tuple(_REGISTRY)


def selections() -> Tuple[str, ...]:
    """Return the values a ``selection`` setting may take: every method, and auto."""
    return names() + (AUTO,)


def preference() -> Tuple[str, ...]:
    """Return the chain's method names best first (by rank): what auto and fallbacks pick."""
    return tuple(m.name for m in sorted(_REGISTRY.values(), key=lambda m: -m.rank)
                 if m.in_chain)


def fallbacks(name: str) -> Tuple[str, ...]:
    """Return ``name``, then the chain's methods ranked below it: what it may fall back to."""
    method = get(name)
    return (name,) + tuple(other for other in preference()
                           if other != name and _REGISTRY[other].rank < method.rank)


def get(name: str) -> Method:
    """Return the method called ``name``; ValueError naming the choices otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f'unknown selection method {name!r}; expected one of '
                         f'{names()}') from None


def select(positions: np.ndarray, probabilities: np.ndarray,
           covariances: Optional[np.ndarray] = None, *, method: str, num_modes: int,
           nms_distance: float = 2.5, merge_max_iterations: int = 10,
           merge_kernels: str = NUMPY_KERNELS,
           should_stop: Optional[Callable[[], bool]] = None) -> Selection:
    """
    Reduce every agent's K modes to M = min(num_modes, K) with the named method.

    Shapes as in :mod:`wta_pruner.pruner.selection`. The result is sorted by
    probability, renormalised over the kept modes, and carries the kept or merged
    covariances. An agent with K <= M passes through sorted and renormalised, whatever
    the method. Zero-sum weights count as uniform. ``should_stop`` makes an anytime
    method (merge, aggregate) stop between iterations; other methods ignore it.
    ``merge_kernels`` names the passes merge and aggregate run
    (:func:`~wta_pruner.pruner.selection.merge_passes`: numpy, or compiled).
    """
    spec = get(method)
    positions, probabilities = prepare_inputs(positions, probabilities, covariances,
                                              num_modes)
    if probabilities.shape[1] <= num_modes:
        return keep_modes(method, positions, probabilities, covariances,
                          order_by_probability(probabilities))
    return spec.run(positions, probabilities, covariances, num_modes,
                    SelectionSettings(nms_distance, merge_max_iterations, merge_kernels),
                    should_stop)


register(Method(
    name=GREEDY, label='greedy', description='the M modes of highest weight',
    run=greedy_selection, cost_stages=(STAGE_GREEDY,), rank=0))
register(Method(
    name=NMS, label='NMS',
    description='MTR non-maximum suppression on final points at nms_distance_m',
    run=nms_selection, cost_stages=(STAGE_NMS,), rank=1,
    details=lambda settings, iterations: [f'{settings.nms_distance:g} m']))
register(Method(
    name=MERGE, label='merging',
    description='probability-weighted K-means of the modes, seeded by the NMS picks',
    run=merge_selection, cost_stages=(STAGE_NMS, STAGE_MERGE_ITERATION, STAGE_MERGE_TAIL),
    rank=2, anytime=True, seeded=True,
    details=lambda settings, iterations: [f'{iterations} it']))
register(Method(
    name=AGGREGATE, label='aggregation',
    description='MultiPath++/Wayformer aggregation: seeds covering the most probability '
                'mass within nms_distance_m, then plain K-means, the largest cluster '
                'split to refill an empty one',
    run=aggregate_selection,
    cost_stages=(STAGE_AGGREGATE_SEEDS, STAGE_AGGREGATE_ITERATION, STAGE_AGGREGATE_TAIL),
    rank=1.5, anytime=True, seeded=True, in_chain=False,
    details=lambda settings, iterations: [f'{iterations} it']))
