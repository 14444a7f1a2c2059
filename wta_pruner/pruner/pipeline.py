"""
The pruning pipeline, as arrays: one message's agents in, the kept modes out.

:class:`AgentBatch` is what a decoder makes of one message: per agent its id, declared
K and T, time step, current pose and flat arrays. :func:`prune` validates them (sizes
per agent; values, poses and limits in one pass per group of agents with the same K, T
and covariances), rescores every group with the EM head where it fits, plans each
group's method under the latency budget, and selects. Kept agents go to ``emit`` in
input order within each group (or into the result); the output order is the input
order of the agents not rejected.

Under a latency budget (a :class:`Timing` with a deadline) each batch runs the best
method whose predicted cost fits the time left (:mod:`wta_pruner.pruner.budget`), merge
stops between iterations when time runs out, and every batch's measured costs train
the cost model, budget or not. No ROS: the node's adapter
(:mod:`wta_pruner.ros.pruning`) decodes into an :class:`AgentBatch` and encodes what
``emit`` receives.
"""

from dataclasses import dataclass, field, replace
import re
import time
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.budget import (Clock, CostModel, MergeMonitor, Plan, plan_selection,
                                      requested_method, STAGE_OUTPUT, STAGE_PUBLISH)
from wta_pruner.pruner.selection import SelectionSettings
from wta_pruner.pruner.validation import (check_forecast, check_limits, check_sizes,
                                          DUPLICATE_AGENT_ID, finite_rows, HEAD_MISMATCH,
                                          INVALID_POSE, INVALID_TIME_STEP, NON_FINITE_OUTPUT,
                                          PROCESSING_FAILED, valid_poses, valid_time_steps,
                                          valid_value_rows)


@dataclass(frozen=True)
class PruningConfig:
    """Selection settings, as the node's parameters carry them."""

    selection: str = registry.MERGE  # a registered method, or auto
    num_modes: int = 6
    nms_distance_m: float = 2.5
    merge_max_iterations: int = 10
    strict: bool = False  # reject, rather than pass on unrescored, agents the head does not fit
    latency_budget_ms: float = 0.0  # received to published; 0: no budget
    # Per-message limits: the work one message can cause is bounded by them.
    max_agents: int = 256
    max_input_modes: int = 128
    max_mode_steps: int = 16384  # K * T of one agent
    # NMS (and merge-seeding) distance per agent_type UNKNOWN, VEHICLE, PEDESTRIAN,
    # CYCLIST (other types count as UNKNOWN); a negative entry uses nms_distance_m.
    class_nms_distance_m: Tuple[float, float, float, float] = (-1.0, -1.0, -1.0, -1.0)
    # Kept modes whose renormalised probability is below this are dropped (never the
    # most probable one) and the rest renormalised again; 0: off.
    min_probability: float = 0.0

    def nms_distances(self, agent_types) -> object:
        """Return the NMS distance of agents of these types: one float, or one per agent."""
        table = np.array([self.nms_distance_m if d < 0 else d
                          for d in self.class_nms_distance_m], dtype=np.float64)
        if (table == self.nms_distance_m).all():
            return self.nms_distance_m
        types = np.asarray(agent_types, dtype=np.int64)
        return table[np.where((types >= 0) & (types < len(table)), types, 0)]


@dataclass
class Timing:
    """The clock, the cost model its measurements train, and the message's deadline."""

    clock: Clock = time.perf_counter
    costs: CostModel = field(default_factory=CostModel)
    deadline_s: Optional[float] = None  # on ``clock``; None: no budget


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


@dataclass
class PruneResult:
    """What happened to each input agent, and the output's ``selection`` text."""

    selection: str = ''
    rejections: List[Tuple[str, str]] = field(default_factory=list)  # (agent_id, reason)
    agents_in: int = 0
    agents_out: int = 0
    kept: dict = field(default_factory=dict)  # index -> (positions, probabilities, covs)
    rescored: int = 0  # agents whose weights the EM head replaced
    not_rescored: int = 0  # agents passed on with their own weights: the head did not fit
    rescore_failed: int = 0  # agents passed on with their own weights: rescoring failed
    outcomes: List[BatchOutcome] = field(default_factory=list)
    # (stage, exception) of every unexpected error that was survived: 'rescore', 'select',
    # 'calibrate', 'output'.
    errors: List[Tuple[str, BaseException]] = field(default_factory=list)
    modes_below_floor: int = 0  # kept modes dropped by min_probability
    values_out: int = 0  # float values of the kept modes: the size of the output
    output: object = None  # what an adapter built from ``kept`` (a message, its bytes)

    @property
    def fallback(self) -> bool:
        """Return true when the budget made any batch fall back or overrun."""
        return any(o.fallback or o.overrun for o in self.outcomes)

    @property
    def stopped(self) -> bool:
        """Return true when the deadline cut any batch's merge short."""
        return any(o.stopped for o in self.outcomes)


@dataclass
class AgentBatch:
    """
    One message's agent forecasts as arrays; ragged: each agent has its own K and T.

    Sequences of N: ``agent_ids``, declared ``num_modes`` K and ``num_steps`` T, and the
    flat float arrays ``positions`` (K*T*2), ``covariances`` (empty or K*T*3) and
    ``probabilities`` (K), unchecked; arrays ``step_s`` (N,) (time steps, seconds; NaN
    for one that is not a normalised Duration) and ``poses`` (N, 7) (current_pose as
    [x, y, z, qx, qy, qz, qw], float64). ``positions`` are offsets from each agent's
    current pose (x, y): float32 as AgentForecast carries them, or float64. Selection,
    merging and rescoring run on them, so nothing depends on where the map's origin is,
    and the kept modes come out as offsets too. ``agent_types`` (N,)
    (AgentForecast constants; None: all UNKNOWN); ``rejections`` (N,) a reason of
    :mod:`wta_pruner.pruner.validation` per agent that its decoder already rejects, or
    None.
    """

    agent_ids: Sequence[str]
    num_modes: Sequence[int]
    num_steps: Sequence[int]
    step_s: np.ndarray
    poses: np.ndarray
    positions: Sequence[np.ndarray]
    covariances: Sequence[np.ndarray]
    probabilities: Sequence[np.ndarray]
    agent_types: Optional[Sequence[int]] = None
    rejections: Optional[Sequence[Optional[str]]] = None  # reasons a decoder found, or None

    def __len__(self) -> int:
        """Return N, the number of agents."""
        return len(self.agent_ids)


# emit(index, positions (M, T, 2), probabilities (M,), covariances (M, T, 3) or None,
# sources (M,): the input mode each kept mode is, or None for merged modes)
Emit = Callable[[int, np.ndarray, np.ndarray, Optional[np.ndarray], Optional[np.ndarray]],
                None]


def _stacked(arrays: list) -> np.ndarray:
    """
    Return ``np.stack`` of equal 1-D arrays; a read-only view when they lie back to back.

    A decoder that gathered every agent's values into one buffer (PredictedObjects)
    spares the pipeline a copy of them.
    """
    first = arrays[0]
    step, start = first.nbytes, first.__array_interface__['data'][0]
    if first.base is not None and first.ndim == 1 and first.flags.c_contiguous and all(
            a.base is first.base and a.dtype == first.dtype and a.shape == first.shape
            and a.__array_interface__['data'][0] == start + i * step
            for i, a in enumerate(arrays)):
        return np.lib.stride_tricks.as_strided(first, (len(arrays),) + first.shape,
                                               (step,) + first.strides, writeable=False)
    return np.stack(arrays)


def _above_floor(probabilities: np.ndarray, floor: float) -> np.ndarray:
    """
    Count per agent (N,) the kept modes at or above ``floor``: a prefix, never empty.

    ``probabilities`` (N, M) are sorted in decreasing order and sum to 1 per row.
    """
    if floor <= 0:
        return np.full(len(probabilities), probabilities.shape[1], dtype=np.int64)
    return np.maximum((probabilities >= floor).sum(axis=1), 1)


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


def describe_selection(config: PruningConfig, iterations: int, rescored: int = 0,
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


def yaw(quaternions: np.ndarray) -> np.ndarray:
    """Return the heading about z of quaternions (..., 4) as [x, y, z, w], radians."""
    q = np.asarray(quaternions, dtype=np.float64)
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _headings(poses: np.ndarray) -> np.ndarray:
    """Yaw (N,) of (N, 7) poses [x, y, z, qx, qy, qz, qw]."""
    return yaw(poses[:, 3:7])


def selection_shape(num_input: int, num_steps: int, has_covariances: bool,
                    num_kept: int) -> tuple:
    """Return the cost model's shape key of a batch's selection: (K, T, covariances, M)."""
    return (int(num_input), int(num_steps), bool(has_covariances), int(num_kept))


def _output_values(agents: int, num_modes: int, num_steps: int, has_covariances: bool) -> int:
    """Count the float values the output messages of a batch carry: the output cost's size."""
    return agents * num_modes * (num_steps * (5 if has_covariances else 2) + 1)


def _plan(config: PruningConfig, timing: Timing, shape: tuple, count: int,
          reserve_s: float) -> Plan:
    if timing.deadline_s is None:
        return plan_selection(config.selection, None, None)
    time_left = timing.deadline_s - timing.clock() - reserve_s
    return plan_selection(config.selection, time_left,
                          lambda method: timing.costs.method_cost(method, shape, count))


def prune(batch: AgentBatch, config: PruningConfig, head=None,
          timing: Optional[Timing] = None, emit: Optional[Emit] = None) -> PruneResult:
    """
    Prune every valid agent of ``batch`` to ``config.num_modes`` modes.

    Each kept agent goes to ``emit(index, positions (M, T, 2), probabilities (M,),
    covariances (M, T, 3) or None)``, timed as the output stage of the budget; without
    ``emit`` the kept arrays are in ``result.kept`` by input index.

    With an EM ``head`` (:mod:`wta_pruner.pruner.em_head`), agents of a K, T and time step
    the head fits are rescored before selection; the others keep their weights, or are
    rejected as ``head_mismatch`` when ``config.strict``. ``timing`` gives the clock,
    the cost model to train and use, and the deadline (see the module docstring);
    without one, a private model on ``time.perf_counter`` and no deadline.

    Nothing raised while rescoring or selecting a batch escapes: rescoring that fails
    leaves the agents their own weights, a method that fails is replaced by greedy, and
    an agent whose result is not finite in float32 is rejected (``non_finite_output``);
    each such error is in ``errors``.
    """
    timing = timing or Timing()
    result = PruneResult(agents_in=len(batch))
    if emit is None:
        def emit(index, positions, probabilities, covariances, sources):
            result.kept[index] = (positions, probabilities, covariances, sources)
    rejections = []
    errors = []
    groups = {}
    seen_ids = set()
    steps_ok = valid_time_steps(batch.step_s).reshape(len(batch))
    for index, agent_id in enumerate(batch.agent_ids):
        num_modes, num_steps = int(batch.num_modes[index]), int(batch.num_steps[index])
        reason = check_limits(index, num_modes, num_steps, config.max_agents,
                              config.max_input_modes, config.max_mode_steps, agent_id)
        if reason is None and batch.rejections is not None:
            reason = batch.rejections[index]  # what the decoder already found wrong
        if reason is None and not steps_ok[index]:
            reason = INVALID_TIME_STEP
        if reason is None and agent_id in seen_ids:
            reason = DUPLICATE_AGENT_ID
        seen_ids.add(agent_id)
        if reason is None:  # values are checked per batch below
            positions = batch.positions[index]
            covariances = batch.covariances[index]
            probabilities = batch.probabilities[index]
            reason = check_sizes(num_modes, num_steps, positions, covariances, probabilities)
        if reason is not None:
            rejections.append((index, reason))
            continue
        key = (num_modes, num_steps, covariances.size > 0)
        groups.setdefault(key, []).append((index, positions, covariances, probabilities))

    batches = []
    for (num_modes, num_steps, has_covariances), members in groups.items():
        positions = _stacked([m[1] for m in members]).reshape(-1, num_modes, num_steps, 2)
        probabilities = _stacked([m[3] for m in members])
        covariances = None
        if has_covariances:
            covariances = np.stack([m[2] for m in members]).reshape(-1, num_modes, num_steps, 3)
        rows = [m[0] for m in members]
        poses = np.asarray(batch.poses, dtype=np.float64).reshape(-1, 7)[rows]
        steps = np.asarray(batch.step_s, dtype=np.float64)[rows]
        types = (np.zeros(len(rows), np.int64) if batch.agent_types is None
                 else np.asarray(batch.agent_types, dtype=np.int64)[rows])
        valid = valid_value_rows(positions, covariances, probabilities)
        pose_ok = valid_poses(poses)
        if not (valid & pose_ok).all():
            for row in np.flatnonzero(~(valid & pose_ok)):
                index, *arrays = members[row]
                reason = (check_forecast(num_modes, num_steps, *arrays)
                          if not valid[row] else INVALID_POSE)
                rejections.append((index, reason))
            valid &= pose_ok
            members = [m for m, ok in zip(members, valid) if ok]
            positions, probabilities = positions[valid], probabilities[valid]
            covariances = None if covariances is None else covariances[valid]
            poses, steps, types = poses[valid], steps[valid], types[valid]
        if members:
            batches.append(((num_modes, num_steps, has_covariances), members, positions,
                            probabilities, covariances, poses, steps, types))

    kept = below_floor = 0
    outcomes = []
    rescored = not_rescored = rescore_failed = 0
    output_count = config.num_modes
    remaining_values = sum(_output_values(len(b[1]), min(output_count, b[0][0]), b[0][1],
                                          b[0][2]) for b in batches)
    for (num_modes, num_steps, has_covariances), members, positions, probabilities, \
            covariances, poses, steps, types in batches:
        rescored_rows = None  # which rows the head rescored: those its calibration is for
        if head is not None:
            from wta_pruner.pruner.em_head import fits
            fitting = fits(head.config, num_modes, num_steps, steps)
            if config.strict and not fitting.all():
                rejections += [(members[row][0], HEAD_MISMATCH)
                               for row in np.flatnonzero(~fitting)]
                remaining_values -= _output_values(int((~fitting).sum()),
                                                   min(output_count, num_modes), num_steps,
                                                   has_covariances)
                members = [m for m, ok in zip(members, fitting) if ok]
                positions, probabilities = positions[fitting], probabilities[fitting]
                covariances = None if covariances is None else covariances[fitting]
                poses, types, fitting = poses[fitting], types[fitting], fitting[fitting]
                if not members:
                    continue
            not_rescored += int((~fitting).sum())
            if fitting.any():
                probabilities, done = _rescored(head, positions, probabilities, covariances,
                                                poses, types, fitting, errors)
                rescored_rows = done
                rescored += int(done.sum())
                rescore_failed += int((fitting & ~done).sum())
        count = len(members)
        kept_modes = min(output_count, num_modes)
        shape = selection_shape(num_modes, num_steps, has_covariances, kept_modes)
        # What must still follow this batch's selection: the output messages of this and
        # the later batches, and publishing them.
        reserve = sum(timing.costs.predict(stage, (), remaining_values) or 0.0
                      for stage in (STAGE_OUTPUT, STAGE_PUBLISH))
        plan = _plan(config, timing, shape, count, reserve)
        method = registry.get(plan.method)
        monitor = None
        if method.anytime:
            _, iteration_stage, tail_stage = method.cost_stages
            monitor = MergeMonitor(
                timing.clock, timing.deadline_s,
                timing.costs.predict(iteration_stage, shape, count),
                reserve + (timing.costs.predict(tail_stage, shape, count) or 0.0))
        started = timing.clock()
        failed = False
        try:
            selected_modes = registry.select(
                positions, probabilities, covariances, method=plan.method,
                num_modes=config.num_modes, nms_distance=config.nms_distances(types),
                merge_max_iterations=config.merge_max_iterations, should_stop=monitor)
        except Exception as error:  # a bug must cost this batch its method, not the node
            errors.append(('select', error))
            failed = True
            try:
                selected_modes = registry.select(positions, probabilities, covariances,
                                                 method=registry.GREEDY,
                                                 num_modes=config.num_modes)
            except Exception as second:
                errors.append(('select', second))
                rejections += [(m[0], PROCESSING_FAILED) for m in members]
                remaining_values -= _output_values(count, kept_modes, num_steps,
                                                   has_covariances)
                continue
        selected = timing.clock()
        if num_modes > config.num_modes and not failed:  # K <= M: no method's cost
            if monitor is not None:
                monitor.observe(timing.costs, shape, count, started, selected,
                                method.cost_stages)
            else:
                timing.costs.observe(method.cost_stages[0], shape, count, selected - started)
        ran = registry.GREEDY if failed else plan.method
        outcomes.append(BatchOutcome(ran, count, selected_modes.iterations,
                                     selected_modes.stopped, plan.fallback, plan.overrun,
                                     failed))
        if rescored_rows is not None and rescored_rows.any():
            selected_modes = _calibrated(head, ran, selected_modes, rescored_rows, errors)
        # Nothing non-finite is published: huge but valid inputs can overflow float32.
        finite = finite_rows(selected_modes.positions, selected_modes.probabilities,
                             selected_modes.covariances)
        counts = _above_floor(selected_modes.probabilities, config.min_probability)
        below_floor += int((selected_modes.probabilities.shape[1] - counts)[finite].sum())
        # Greedy and NMS keep input modes: their indices go out, for what the input
        # carried per mode (path orientations). Merged modes are new, unless the merge
        # stopped before its first iteration (then they are the seeds).
        sources = (selected_modes.source_indices if selected_modes.assignment is None
                   else None)
        for row, member in enumerate(members):
            if not finite[row]:
                rejections.append((member[0], NON_FINITE_OUTPUT))
                continue
            keep = counts[row]
            probabilities_kept = selected_modes.probabilities[row, :keep]
            if keep < selected_modes.probabilities.shape[1]:
                probabilities_kept = probabilities_kept / probabilities_kept.sum()
            try:
                emit(member[0], selected_modes.positions[row, :keep], probabilities_kept,
                     None if selected_modes.covariances is None
                     else selected_modes.covariances[row, :keep],
                     None if sources is None else sources[row, :keep])
            except Exception as error:  # the output builder's bug costs this agent only
                errors.append(('output', error))
                rejections.append((member[0], PROCESSING_FAILED))
                continue
            kept += 1
        values = _output_values(count, kept_modes, num_steps, has_covariances)
        timing.costs.observe(STAGE_OUTPUT, (), values, timing.clock() - selected)
        remaining_values -= values
        result.values_out += values

    # Rejections in input order, as a per-agent pass gives them.
    result.rejections = [(batch.agent_ids[index], reason)
                         for index, reason in sorted(rejections)]
    iterations = max((o.iterations for o in outcomes), default=0)
    result.selection = describe_selection(config, iterations, rescored,
                                          not_rescored + rescore_failed, outcomes)
    result.agents_out = kept
    result.modes_below_floor = below_floor
    result.rescored, result.not_rescored = rescored, not_rescored
    result.rescore_failed, result.outcomes, result.errors = rescore_failed, outcomes, errors
    return result


def _calibrated(head, method: str, selected, rows: np.ndarray, errors: list):
    """
    Return the selection with the head's calibration for ``method`` on the ``rows``.

    Temperature scaling keeps the order of the kept modes, so which are kept and in
    which order stay; only their probabilities change, before ``min_probability``. When
    it raises, the selection stays as it is (the error goes to ``errors``).
    """
    from wta_pruner.pruner.em_head import calibrate_kept
    try:
        probabilities = calibrate_kept(head.config, method, selected.probabilities, rows)
    except Exception as error:  # a bug here must cost the agents their calibration only
        errors.append(('calibrate', error))
        return selected
    if probabilities is selected.probabilities:
        return selected
    return replace(selected, probabilities=probabilities)


def _rescored(head, positions: np.ndarray, probabilities: np.ndarray,
              covariances: Optional[np.ndarray], poses: np.ndarray, types: np.ndarray,
              fitting: np.ndarray, errors: list) -> tuple:
    """
    Return the weights with the ``fitting`` rows rescored, and which rows were (N,) bool.

    A row whose new weights are not finite keeps its own, as do all rows when the head
    raises (the error goes to ``errors``).
    """
    from wta_pruner.pruner.em_head import rescore
    done = np.zeros(len(fitting), dtype=bool)
    # All rows fit in the usual case: views, not copies of megabytes of paths.
    fit = slice(None) if fitting.all() else fitting
    try:
        # Positions are offsets from the current pose: the agent sits at the origin.
        new = rescore(head, positions[fit], probabilities[fit],
                      np.zeros((len(positions[fit]), 2)), _headings(poses[fit]),
                      None if covariances is None else covariances[fit], types[fit])
    except Exception as error:  # a bug in the head must cost the agents their rescoring only
        errors.append(('rescore', error))
        return probabilities, done
    with np.errstate(invalid='ignore'):
        usable = np.isfinite(new).all(axis=1) & (new.sum(axis=1) > 0)
    rows = np.flatnonzero(fitting)[usable]
    weights = probabilities.astype(np.float64)
    weights[rows] = new[usable]
    done[rows] = True
    return weights, done
