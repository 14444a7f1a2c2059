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
import time
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.budget import (Clock, CostModel, MergeMonitor, Plan, plan_selection,
                                      STAGE_OUTPUT, STAGE_PUBLISH)
from wta_pruner.pruner.outcomes import BatchOutcome, describe_selection
from wta_pruner.pruner.poses import headings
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
    # The passes of merge and aggregate: 'numpy' or 'compiled' (numba), chosen at
    # configure time (:func:`wta_pruner.pruner.selection.merge_passes`).
    merge_kernels: str = 'numpy'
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


@dataclass
class AgentGroup:
    """
    The agents of one message that share K, T and whether they carry covariances, stacked.

    ``rows`` (N,) are their indices in the input :class:`AgentBatch`; ``positions``
    (N, K, T, 2) offsets from ``poses[:, :2]``, ``probabilities`` (N, K), ``covariances``
    (N, K, T, 3) or None, ``poses`` (N, 7), ``step_s`` (N,) seconds, ``agent_types`` (N,).
    """

    num_modes: int
    num_steps: int
    has_covariances: bool
    rows: np.ndarray
    positions: np.ndarray
    probabilities: np.ndarray
    covariances: Optional[np.ndarray]
    poses: np.ndarray
    step_s: np.ndarray
    agent_types: np.ndarray

    def __len__(self) -> int:
        """Return N, the number of agents."""
        return len(self.rows)

    def subset(self, keep: np.ndarray) -> 'AgentGroup':
        """Return the group of the agents where ``keep`` (N,) is true."""
        return AgentGroup(
            self.num_modes, self.num_steps, self.has_covariances, self.rows[keep],
            self.positions[keep], self.probabilities[keep],
            None if self.covariances is None else self.covariances[keep], self.poses[keep],
            self.step_s[keep], self.agent_types[keep])

    def output_values(self, num_kept: int) -> int:
        """Count the float values its output carries with ``num_kept`` modes kept."""
        return _output_values(len(self), min(num_kept, self.num_modes), self.num_steps,
                              self.has_covariances)


def screen(batch: AgentBatch, config: PruningConfig) -> Tuple[dict, list]:
    """
    Check each agent before any array is stacked; group the ones that pass by shape.

    In order: the per-message limits (before any array is read), what the decoder found,
    a repeated agent_id (the first wins), the array sizes, the time step. Return
    ({(K, T, has covariances): [input index, ...]}, [(input index, reason), ...]).
    """
    members, rejections, seen_ids = {}, [], set()
    steps_ok = valid_time_steps(batch.step_s).reshape(len(batch))
    for index, agent_id in enumerate(batch.agent_ids):
        num_modes, num_steps = int(batch.num_modes[index]), int(batch.num_steps[index])
        reason = check_limits(index, num_modes, num_steps, config.max_agents,
                              config.max_input_modes, config.max_mode_steps, agent_id)
        if reason is None and batch.rejections is not None:
            reason = batch.rejections[index]  # what the decoder already found wrong
        if reason is None and agent_id in seen_ids:
            reason = DUPLICATE_AGENT_ID
        seen_ids.add(agent_id)
        if reason is None:  # values are checked per group, in stack_groups
            reason = check_sizes(num_modes, num_steps, batch.positions[index],
                                 batch.covariances[index], batch.probabilities[index])
        if reason is None and not steps_ok[index]:  # K = 0 is zero_modes, whatever its step
            reason = INVALID_TIME_STEP
        if reason is not None:
            rejections.append((index, reason))
            continue
        key = (num_modes, num_steps, batch.covariances[index].size > 0)
        members.setdefault(key, []).append(index)
    return members, rejections


def stack_groups(batch: AgentBatch, members: dict, rejections: list) -> List[AgentGroup]:
    """
    Stack each shape's agents into an :class:`AgentGroup` and check their values.

    One pass per array of a group: finite positions, valid covariances and weights, a
    usable current pose; an agent that fails is named by :func:`check_forecast` (or
    ``invalid_current_pose``) in ``rejections`` and left out. Groups left empty are
    dropped.
    """
    all_poses = np.asarray(batch.poses, dtype=np.float64).reshape(-1, 7)
    all_steps = np.asarray(batch.step_s, dtype=np.float64)
    groups = []
    for (num_modes, num_steps, has_covariances), indices in members.items():
        rows = np.asarray(indices, dtype=np.int64)
        positions = _stacked([batch.positions[i] for i in indices]).reshape(
            -1, num_modes, num_steps, 2)
        probabilities = _stacked([batch.probabilities[i] for i in indices])
        covariances = None
        if has_covariances:
            covariances = np.stack([batch.covariances[i] for i in indices]).reshape(
                -1, num_modes, num_steps, 3)
        types = (np.zeros(len(rows), np.int64) if batch.agent_types is None
                 else np.asarray(batch.agent_types, dtype=np.int64)[rows])
        group = AgentGroup(num_modes, num_steps, has_covariances, rows, positions,
                           probabilities, covariances, all_poses[rows], all_steps[rows],
                           types)
        valid = valid_value_rows(positions, covariances, probabilities)
        pose_ok = valid_poses(group.poses)
        if not (valid & pose_ok).all():
            for row in np.flatnonzero(~(valid & pose_ok)):
                index = int(rows[row])
                reason = INVALID_POSE if valid[row] else check_forecast(
                    num_modes, num_steps, batch.positions[index], batch.covariances[index],
                    batch.probabilities[index])
                rejections.append((index, reason))
            group = group.subset(valid & pose_ok)
        if len(group):
            groups.append(group)
    return groups


def validated_groups(batch: AgentBatch, config: PruningConfig) -> tuple:
    """
    Return ([AgentGroup], [(input index, reason)]): the valid agents, and the others.

    :func:`screen`, then :func:`stack_groups`: what the node prunes, and what the
    offline tools read from logs (the same agents, rejected for the same reasons).
    """
    members, rejections = screen(batch, config)
    return stack_groups(batch, members, rejections), rejections


@dataclass
class _Tally:
    """What the stages counted over a message's groups."""

    rescored: int = 0
    not_rescored: int = 0
    rescore_failed: int = 0
    kept: int = 0
    below_floor: int = 0


def rescore_group(group: AgentGroup, head, config: PruningConfig, tally: _Tally,
                  rejections: list, errors: list) -> tuple:
    """
    Rescore the agents of ``group`` that ``head`` fits; return (group, rescored rows).

    Under ``config.strict`` the agents it does not fit are rejected (``head_mismatch``)
    and left out of the returned group (possibly empty); otherwise they keep their
    weights. The rescored rows (N,) bool, or None without a head, are the ones its
    calibration applies to.
    """
    if head is None:
        return group, None
    from wta_pruner.pruner.em_head import fits
    fitting = fits(head.config, group.num_modes, group.num_steps, group.step_s)
    if config.strict and not fitting.all():
        rejections += [(int(index), HEAD_MISMATCH) for index in group.rows[~fitting]]
        group, fitting = group.subset(fitting), fitting[fitting]
        if not len(group):
            return group, None
    tally.not_rescored += int((~fitting).sum())
    if not fitting.any():
        return group, None
    probabilities, done = _rescored(head, group.positions, group.probabilities,
                                    group.covariances, group.poses, group.agent_types,
                                    fitting, errors)
    tally.rescored += int(done.sum())
    tally.rescore_failed += int((fitting & ~done).sum())
    group.probabilities = probabilities
    return group, done


def select_group(group: AgentGroup, config: PruningConfig, timing: Timing,
                 reserve_s: float, errors: list) -> tuple:
    """
    Plan the group's method under the budget and run it; return (selection, outcome).

    ``reserve_s`` is what must still follow this selection (outputs, publishing). A
    method that raises is answered with greedy; when greedy raises too, the selection
    is None. Every measured cost trains the cost model.
    """
    count = len(group)
    shape = selection_shape(group.num_modes, group.num_steps, group.has_covariances,
                            min(config.num_modes, group.num_modes))
    plan = _plan(config, timing, shape, count, reserve_s)
    method = registry.get(plan.method)
    monitor = None
    if method.anytime:
        _, iteration_stage, tail_stage = method.cost_stages
        monitor = MergeMonitor(
            timing.clock, timing.deadline_s,
            timing.costs.predict(iteration_stage, shape, count),
            reserve_s + (timing.costs.predict(tail_stage, shape, count) or 0.0))
    started = timing.clock()
    failed = False
    try:
        selected = registry.select(
            group.positions, group.probabilities, group.covariances, method=plan.method,
            num_modes=config.num_modes, nms_distance=config.nms_distances(group.agent_types),
            merge_max_iterations=config.merge_max_iterations,
            merge_kernels=config.merge_kernels, should_stop=monitor)
    except Exception as error:  # a bug must cost this group its method, not the node
        errors.append(('select', error))
        failed = True
        try:
            selected = registry.select(group.positions, group.probabilities,
                                       group.covariances, method=registry.GREEDY,
                                       num_modes=config.num_modes)
        except Exception as second:
            errors.append(('select', second))
            return None, None
    finished = timing.clock()
    if group.num_modes > config.num_modes and not failed:  # K <= M: no method's cost
        if monitor is not None:
            monitor.observe(timing.costs, shape, count, started, finished,
                            method.cost_stages)
        else:
            timing.costs.observe(method.cost_stages[0], shape, count, finished - started)
    outcome = BatchOutcome(registry.GREEDY if failed else plan.method, count,
                           selected.iterations, selected.stopped, plan.fallback,
                           plan.overrun, failed)
    return selected, outcome


def emit_group(group: AgentGroup, selected, config: PruningConfig, emit: Emit,
               tally: _Tally, rejections: list, errors: list) -> None:
    """
    Send each agent's kept modes to ``emit``, after the probability floor.

    Nothing non-finite is published (huge but valid inputs can overflow float32): such
    an agent is rejected (``non_finite_output``), and one whose output ``emit`` fails to
    build (``processing_failed``).
    """
    finite = finite_rows(selected.positions, selected.probabilities, selected.covariances)
    counts = _above_floor(selected.probabilities, config.min_probability)
    tally.below_floor += int((selected.probabilities.shape[1] - counts)[finite].sum())
    # Greedy and NMS keep input modes: their indices go out, for what the input carried
    # per mode (path poses). Merged modes are new, unless the merge stopped before its
    # first iteration (then they are the seeds).
    sources = selected.source_indices if selected.assignment is None else None
    for row, index in enumerate(group.rows.tolist()):
        if not finite[row]:
            rejections.append((index, NON_FINITE_OUTPUT))
            continue
        keep = counts[row]
        probabilities = selected.probabilities[row, :keep]
        if keep < selected.probabilities.shape[1]:
            probabilities = probabilities / probabilities.sum()
        try:
            emit(index, selected.positions[row, :keep], probabilities,
                 None if selected.covariances is None else selected.covariances[row, :keep],
                 None if sources is None else sources[row, :keep])
        except Exception as error:  # the output builder's bug costs this agent only
            errors.append(('output', error))
            rejections.append((index, PROCESSING_FAILED))
            continue
        tally.kept += 1


def prune(batch: AgentBatch, config: PruningConfig, head=None,
          timing: Optional[Timing] = None, emit: Optional[Emit] = None) -> PruneResult:
    """
    Prune every valid agent of ``batch`` to ``config.num_modes`` modes.

    The stages: :func:`validated_groups` (checks and stacking), then per group
    :func:`rescore_group` (the EM head), :func:`select_group` (the method under the
    budget) and :func:`emit_group` (the kept modes out). Each kept agent goes to
    ``emit(index, positions (M, T, 2), probabilities (M,), covariances (M, T, 3) or
    None, sources)``, timed as the output stage of the budget; without ``emit`` the
    kept arrays are in ``result.kept`` by input index.

    With an EM ``head`` (:mod:`wta_pruner.pruner.em_head`), agents of a K, T and time step
    the head fits are rescored before selection; the others keep their weights, or are
    rejected as ``head_mismatch`` when ``config.strict``. ``timing`` gives the clock,
    the cost model to train and use, and the deadline (see the module docstring);
    without one, a private model on ``time.perf_counter`` and no deadline.

    Nothing raised while rescoring or selecting a group escapes: rescoring that fails
    leaves the agents their own weights, a method that fails is replaced by greedy, and
    an agent whose result is not finite in float32 is rejected (``non_finite_output``);
    each such error is in ``errors``.
    """
    timing = timing or Timing()
    result = PruneResult(agents_in=len(batch))
    if emit is None:
        def emit(index, positions, probabilities, covariances, sources):
            result.kept[index] = (positions, probabilities, covariances, sources)
    groups, rejections = validated_groups(batch, config)
    errors, outcomes, tally = [], [], _Tally()
    # What must still follow a group's selection: the outputs of it and of the later
    # groups, and publishing them.
    remaining_values = sum(group.output_values(config.num_modes) for group in groups)
    for group in groups:
        planned_values = group.output_values(config.num_modes)
        group, rescored_rows = rescore_group(group, head, config, tally, rejections, errors)
        if not len(group):
            remaining_values -= planned_values
            continue
        values = group.output_values(config.num_modes)
        remaining_values -= planned_values - values  # agents the head refused (strict)
        reserve = sum(timing.costs.predict(stage, (), remaining_values) or 0.0
                      for stage in (STAGE_OUTPUT, STAGE_PUBLISH))
        selected, outcome = select_group(group, config, timing, reserve, errors)
        if selected is None:  # greedy raised too
            rejections += [(int(index), PROCESSING_FAILED) for index in group.rows]
            remaining_values -= values
            continue
        selected_at = timing.clock()
        outcomes.append(outcome)
        if rescored_rows is not None and rescored_rows.any():
            selected = _calibrated(head, outcome.method, selected, rescored_rows, errors)
        emit_group(group, selected, config, emit, tally, rejections, errors)
        timing.costs.observe(STAGE_OUTPUT, (), values, timing.clock() - selected_at)
        remaining_values -= values
        result.values_out += values

    # Rejections in input order, as a per-agent pass gives them.
    result.rejections = [(batch.agent_ids[index], reason)
                         for index, reason in sorted(rejections)]
    iterations = max((o.iterations for o in outcomes), default=0)
    result.selection = describe_selection(config, iterations, tally.rescored,
                                          tally.not_rescored + tally.rescore_failed, outcomes)
    result.agents_out = tally.kept
    result.modes_below_floor = tally.below_floor
    result.rescored, result.not_rescored = tally.rescored, tally.not_rescored
    result.rescore_failed, result.outcomes, result.errors = tally.rescore_failed, outcomes, errors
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
                      np.zeros((len(positions[fit]), 2)), headings(poses[fit]),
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
