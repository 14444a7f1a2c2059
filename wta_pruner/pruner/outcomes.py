"""
What ran on a message, and the output's ``selection`` text that says so.

A :class:`BatchOutcome` per group of agents; :func:`describe_selection` writes the
text ('em+nms(2.5 m)', 'merge(4 it, budget); greedy(overrun)', ...) and
:func:`parse_selection` reads it back (docs/latency-budget.md).
"""

from dataclasses import dataclass
import re
from typing import List, Optional

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.budget import requested_method
from wta_pruner.pruner.selection import SelectionSettings


@dataclass(frozen=True)
class BatchOutcome:
    """What ran on one batch of agents (one K, T, covariances group)."""

    method: str
    agents: int
    iterations: int = 0
    stopped: bool = False  # merge cut short by the deadline
    fallback: bool = False  # the budget chose a cheaper method than requested
    overrun: bool = False  # nothing fitted the time left: greedy, published late
    error: bool = False  # the planned method raised: greedy instead


def describe_method(outcome: BatchOutcome, nms_distance_m: float,
                    per_class: bool = False) -> str:
    """
    Format what ran on a batch: 'nms(2.5 m)', 'merge(4 it)', 'greedy'.

    Budget tags follow the details: 'merge(2 it, budget)' (stopped by the deadline),
    'nms(2.5 m, fallback)', 'greedy(fallback)', 'greedy(overrun)'; ``per_class``:
    'nms(2.5 m, per class)' (the distance by agent type, 2.5 m the default).
    """
    method = registry.get(outcome.method)
    details = list(method.details(SelectionSettings(nms_distance=nms_distance_m),
                                  outcome.iterations))
    if per_class and (method.seeded or method.name == registry.NMS):
        details.append('per class')
    if outcome.stopped:
        details.append('budget')
    if outcome.error:
        details.append('error')
    elif outcome.overrun:
        details.append('overrun')
    elif outcome.fallback:
        details.append('fallback')
    return outcome.method + (f'({", ".join(details)})' if details else '')


def describe_selection(config, iterations: int, rescored: int = 0,
                       not_rescored: int = 0, outcomes: Optional[List[BatchOutcome]] = None
                       ) -> str:
    """
    Format the output's ``selection`` string: rescoring, method and what it used.

    Batches with the same outcome share one entry (merge with the most iterations any
    of them took); batches that differ, as under a budget, give entries joined by '; '.
    Without ``outcomes`` the requested method is described with ``iterations``.
    """
    if not outcomes:
        outcomes = [BatchOutcome(requested_method(config.selection), 0, iterations)]
    entries = {}
    for outcome in outcomes:
        key = (outcome.method, outcome.stopped, outcome.fallback, outcome.overrun,
               outcome.error)
        if key not in entries or outcome.iterations > entries[key].iterations:
            entries[key] = outcome
    per_class = not np.isscalar(config.nms_distances(()))
    method = '; '.join(describe_method(o, config.nms_distance_m, per_class)
                       for o in entries.values())
    if rescored and not_rescored:
        return f'em(partial: {not_rescored} not rescored)+{method}'
    return f'em+{method}' if rescored else method


_RESCORING = re.compile(r'em(?:\(partial: \d+ not rescored\))?\+')


def parse_selection(text: str) -> tuple:
    """
    Split a ``selection`` string into (rescoring prefix, [(method, [details]), ...]).

    ValueError when ``text`` is not of the form :func:`describe_selection` writes.
    """
    prefix = _RESCORING.match(text)
    rest = text[prefix.end():] if prefix else text
    entries = []
    entry = re.compile('(' + '|'.join(map(re.escape, registry.names()))
                       + r')(?:\(([^()]*)\))?$')
    for part in rest.split('; '):
        match = entry.match(part)
        if match is None:
            raise ValueError(f'not a selection string: {text!r}')
        details = [d for d in (match.group(2) or '').split(', ') if d]
        entries.append((match.group(1), details))
    return (prefix.group(0) if prefix else ''), entries
