"""
Pruning under a latency budget: measured costs, predictions, and the fallback chain.

A planner on a fixed cycle is better served by a less precise answer on time than by
the best answer late. The pruner therefore learns what each stage of its own work
costs (:class:`CostModel`, from running measurements per stage, batch shape and batch
size), and before each batch picks the best method whose predicted cost fits the time
left (:func:`plan_selection`), down the registry's chain by rank
(:func:`wta_pruner.pruner.methods.preference`: merge, else NMS, else greedy). An anytime
method (merge) has a :class:`MergeMonitor` as its ``should_stop``, so a merge that runs
short of time stops between iterations with a valid M-mode set.

Times are seconds on an injectable clock (any callable returning seconds; the node
uses ``time.perf_counter``), so tests are deterministic. Plain Python and numpy, no ROS.
"""

from collections import deque, OrderedDict
from dataclasses import dataclass
import math
from typing import Callable, Dict, Hashable, Optional

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.methods import (AUTO, STAGE_GREEDY, STAGE_MERGE_ITERATION,  # noqa: F401
                                       STAGE_MERGE_TAIL, STAGE_NMS)

# Stages the cost model learns besides the methods' own (``Method.cost_stages``).
STAGE_OUTPUT = 'output'  # building the output messages of a batch
STAGE_PUBLISH = 'publish'  # serialising and sending the whole output message

Clock = Callable[[], float]


class CostModel:
    """
    Running measurements of stage costs, and predictions from them.

    A measurement is (stage, shape, count, seconds): ``shape`` is whatever fixes the
    cost per item (for selection (K, T, covariances, M)), ``count`` the items of the
    batch (agents, or output values). Counts are bucketed by powers of two, and each
    (stage, shape, bucket) keeps the last ``window`` measurements. A prediction is the
    ``quantile`` of its bucket, per item times the count; from a larger bucket when its
    own is empty (a bigger batch costs at least as much), else scaled up linearly from
    the nearest smaller one (which overestimates, as fixed overheads scale too). None
    when the stage was never measured at this shape.

    At most ``max_keys`` (stage, shape) pairs are kept: the one least recently measured
    goes first, so a stream of ever new shapes cannot grow the model without bound.
    """

    def __init__(self, window: int = 64, quantile: float = 0.9, max_keys: int = 256) -> None:
        if window < 1 or not 0.0 <= quantile <= 1.0 or max_keys < 1:
            raise ValueError(f'need window >= 1, 0 <= quantile <= 1 and max_keys >= 1, got '
                             f'{window}, {quantile}, {max_keys}')
        self.window = window
        self.quantile = quantile
        self.max_keys = max_keys
        self._buckets: Dict[tuple, Dict[int, deque]] = OrderedDict()

    def __len__(self) -> int:
        """Return how many (stage, shape) pairs the model keeps measurements of."""
        return len(self._buckets)

    def observe(self, stage: str, shape: Hashable, count: int, seconds: float) -> None:
        """Record that ``stage`` took ``seconds`` on ``count`` items of ``shape``."""
        if count < 1 or not math.isfinite(seconds):
            return
        key = (stage, shape)
        if key in self._buckets:
            self._buckets.move_to_end(key)
        elif len(self._buckets) >= self.max_keys:
            self._buckets.popitem(last=False)
        buckets = self._buckets.setdefault(key, {})
        bucket = buckets.setdefault(int(count).bit_length(), deque(maxlen=self.window))
        bucket.append((int(count), max(float(seconds), 0.0)))

    def measurements(self, stage: str, shape: Hashable) -> int:
        """Return how many measurements of ``stage`` at ``shape`` are kept."""
        return sum(len(b) for b in self._buckets.get((stage, shape), {}).values())

    def predict(self, stage: str, shape: Hashable, count: int) -> Optional[float]:
        """Predict the seconds of ``stage`` on ``count`` items of ``shape``; None if unknown."""
        buckets = self._buckets.get((stage, shape))
        if not buckets or count < 1:
            return None
        wanted = int(count).bit_length()
        if wanted in buckets:
            per_item = [seconds / n for n, seconds in buckets[wanted]]
            return self._quantile(per_item) * count
        larger = [b for b in buckets if b > wanted]
        if larger:
            return self._quantile([seconds for _, seconds in buckets[min(larger)]])
        per_item = [seconds / n for n, seconds in buckets[max(buckets)]]
        return self._quantile(per_item) * count

    def method_cost(self, method: str, shape: Hashable, count: int) -> Optional[float]:
        """
        Predict the seconds of one selection method on a batch; None if never measured.

        The sum over the method's ``cost_stages``: for merge its seeds (NMS), one
        iteration and its tail, the least a merge that is allowed to start will do.
        """
        parts = [self.predict(stage, shape, count)
                 for stage in registry.get(method).cost_stages]
        return None if any(p is None for p in parts) else sum(parts)

    def _quantile(self, values: list) -> float:
        # The nearest-rank quantile: a measured value, never an interpolation.
        ordered = sorted(values)
        rank = max(int(math.ceil(self.quantile * len(ordered))), 1)
        return ordered[min(rank, len(ordered)) - 1]


@dataclass(frozen=True)
class Plan:
    """The method to run on a batch, and whether the budget forced it down the chain."""

    method: str
    fallback: bool = False  # a better method was requested (or, for auto, the best)
    overrun: bool = False  # not even the last of the chain was predicted to fit: late


def requested_method(selection: str) -> str:
    """Return the method a ``selection`` parameter asks for: auto asks for the best."""
    choices = registry.selections()
    if selection not in choices:
        raise ValueError(f'selection must be one of {", ".join(choices)}; got {selection!r}')
    return registry.preference()[0] if selection == AUTO else selection


def plan_selection(selection: str, time_left_s: Optional[float],
                   predict_cost: Callable[[str], Optional[float]]) -> Plan:
    """
    Choose the best method from the requested one down the chain whose cost fits.

    ``selection`` is a registered method or auto (which requests the best);
    ``time_left_s`` is None for no budget (the requested method runs).
    ``predict_cost(method)`` gives predicted seconds, or None for a method never
    measured, which is taken to fit while any time is left, so that it gets measured
    (a merge stays anytime). When nothing fits, the last of the chain (greedy) runs
    anyway: the message is published late rather than not at all.
    """
    wanted = requested_method(selection)
    if time_left_s is None:
        return Plan(wanted)
    chain = registry.fallbacks(wanted)
    for method in chain:
        cost = predict_cost(method)
        if (time_left_s > 0 and cost is None) or (cost is not None and cost <= time_left_s):
            return Plan(method, fallback=method != wanted)
    return Plan(chain[-1], fallback=wanted != chain[-1], overrun=True)


class MergeMonitor:
    """
    The ``should_stop`` of an anytime merge: checks a deadline, records when it is asked.

    Asked before every iteration, it says stop when ``clock() + iteration_s + reserve_s``
    would pass ``deadline_s`` (the next iteration, and what must still follow it, would
    not fit). With ``deadline_s`` None it never stops and only records. The recorded
    check times split a merge's measured cost into seeds, iterations and tail
    (:meth:`observe`).
    """

    def __init__(self, clock: Clock, deadline_s: Optional[float] = None,
                 iteration_s: Optional[float] = None, reserve_s: float = 0.0) -> None:
        self._clock = clock
        self._limit = None if deadline_s is None else (
            deadline_s - (iteration_s or 0.0) - reserve_s)
        self.checks = []
        self.stopped = False

    def __call__(self) -> bool:
        """Return true to stop the merge before its next iteration."""
        now = self._clock()
        self.checks.append(now)
        self.stopped = self._limit is not None and now > self._limit
        return self.stopped

    def observe(self, costs: CostModel, shape: Hashable, count: int, started_s: float,
                finished_s: float,
                stages: tuple = (STAGE_NMS, STAGE_MERGE_ITERATION, STAGE_MERGE_TAIL)) -> None:
        """Teach ``costs`` the seeds, per-iteration and tail costs of the merge just run."""
        if not self.checks:
            return
        seeds, iteration, tail = stages
        costs.observe(seeds, shape, count, self.checks[0] - started_s)
        for before, after in zip(self.checks, self.checks[1:]):
            costs.observe(iteration, shape, count, after - before)
        costs.observe(tail, shape, count, finished_s - self.checks[-1])
