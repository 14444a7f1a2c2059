"""
A ForecastArray in, a pruned ForecastArray out: validation, batching, selection.

Agents are grouped by (K, T, has covariances) after a per-agent check of their
declared sizes; the values of each group are checked in one pass over the stacked
arrays (:mod:`wta_pruner.pruner.validation` names the reason of any agent that fails),
and each group goes through :func:`wta_pruner.pruner.selection.select` as one batch.
The output keeps the input header and the input order of the agents not rejected.

Under a latency budget (a :class:`Timing` with a deadline) each batch runs the best
method whose predicted cost fits the time left (:mod:`wta_pruner.pruner.budget`), merge
stops between iterations when time runs out, and every batch's measured costs train
the cost model, budget or not.
"""

from dataclasses import dataclass, field
import re
import time
from typing import List, Optional, Tuple

import numpy as np

from wta_pruner.pruner import selection as core_selection
from wta_pruner.pruner.budget import (Clock, CostModel, MergeMonitor, Plan, plan_selection,
                                    requested_method, STAGE_MERGE_ITERATION,
                                    STAGE_MERGE_TAIL, STAGE_OUTPUT, STAGE_PUBLISH)
from wta_pruner.pruner.validation import (check_forecast, check_limits, check_sizes,
                                        DUPLICATE_AGENT_ID, finite_rows, HEAD_MISMATCH,
                                        INVALID_POSE, NON_FINITE_OUTPUT, PROCESSING_FAILED,
                                        valid_poses, valid_value_rows)
from wta_pruner.ros.conversions import agent_forecast, float32_values
from wta_pruner.ros.forecast_cdr import EncodedForecastArray, OutputAgent
from wta_pruner_msgs.msg import ForecastArray


@dataclass(frozen=True)
class PruningConfig:
    """Selection settings, as the node's parameters carry them."""

    selection: str = core_selection.MERGE  # greedy | nms | merge | auto
    num_modes: int = 6
    nms_distance_m: float = 2.5
    merge_max_iterations: int = 10
    strict: bool = False  # reject, rather than pass on unrescored, agents the head does not fit
    latency_budget_ms: float = 0.0  # received to published; 0: no budget
    # Per-message limits: the work one message can cause is bounded by them.
    max_agents: int = 256
    max_input_modes: int = 128
    max_mode_steps: int = 16384  # K * T of one agent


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
    """The output message and what happened to each input agent."""

    output: object  # a ForecastArray, or what the ``output`` builder makes
    rejections: List[Tuple[str, str]] = field(default_factory=list)  # (agent_id, reason)
    agents_in: int = 0
    rescored: int = 0  # agents whose weights the EM head replaced
    not_rescored: int = 0  # agents passed on with their own weights: the head did not fit
    rescore_failed: int = 0  # agents passed on with their own weights: rescoring failed
    outcomes: List[BatchOutcome] = field(default_factory=list)
    # (stage, exception) of every unexpected error that was survived: 'rescore', 'select'.
    errors: List[Tuple[str, BaseException]] = field(default_factory=list)

    @property
    def agents_out(self) -> int:
        """Agents in the output message."""
        return len(self.output.agents)

    @property
    def fallback(self) -> bool:
        """Return true when the budget made any batch fall back or overrun."""
        return any(o.fallback or o.overrun for o in self.outcomes)

    @property
    def stopped(self) -> bool:
        """Return true when the deadline cut any batch's merge short."""
        return any(o.stopped for o in self.outcomes)


def describe_method(outcome: BatchOutcome, nms_distance_m: float) -> str:
    """
    Format what ran on a batch: 'nms(2.5 m)', 'merge(4 it)', 'greedy'.

    Budget tags follow the details: 'merge(2 it, budget)' (stopped by the deadline),
    'nms(2.5 m, fallback)', 'greedy(fallback)', 'greedy(overrun)'.
    """
    details = {core_selection.NMS: [f'{nms_distance_m:g} m'],
               core_selection.MERGE: [f'{outcome.iterations} it']}.get(outcome.method, [])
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
    method = '; '.join(describe_method(o, config.nms_distance_m) for o in entries.values())
    if rescored and not_rescored:
        return f'em(partial: {not_rescored} not rescored)+{method}'
    return f'em+{method}' if rescored else method


_ENTRY = re.compile(r'(greedy|nms|merge)(?:\(([^()]*)\))?$')
_RESCORING = re.compile(r'em(?:\(partial: \d+ not rescored\))?\+')


def parse_selection(text: str) -> tuple:
    """
    Split a ``selection`` string into (rescoring prefix, [(method, [details]), ...]).

    ValueError when ``text`` is not of the form :func:`describe_selection` writes.
    """
    prefix = _RESCORING.match(text)
    rest = text[prefix.end():] if prefix else text
    entries = []
    for part in rest.split('; '):
        match = _ENTRY.match(part)
        if match is None:
            raise ValueError(f'not a selection string: {text!r}')
        details = [d for d in (match.group(2) or '').split(', ') if d]
        entries.append((match.group(1), details))
    return (prefix.group(0) if prefix else ''), entries


def _pose_values(agent) -> tuple:
    p, q = agent.current_pose.position, agent.current_pose.orientation
    return (p.x, p.y, p.z, q.x, q.y, q.z, q.w)


def _headings(poses: np.ndarray) -> np.ndarray:
    """Yaw (N,) of (N, 7) poses [x, y, z, qx, qy, qz, qw], as ``heading_of`` gives it."""
    qx, qy, qz, qw = poses[:, 3], poses[:, 4], poses[:, 5], poses[:, 6]
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _step_seconds(agent) -> float:
    return agent.time_step.sec + 1e-9 * agent.time_step.nanosec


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


class MessageOutput:
    """Build the output as rclpy messages: AgentForecast agents in a ForecastArray."""

    @staticmethod
    def agent(source, positions: np.ndarray, probabilities: np.ndarray,
              covariances: Optional[np.ndarray]):
        """Build one output agent from its input agent and the kept arrays."""
        return agent_forecast(source.agent_id, source.agent_type, source.current_pose,
                              source.time_step, positions, probabilities, covariances)

    @staticmethod
    def array(header, agents: list, selection: str):
        """Build the output message."""
        return ForecastArray(header=header, agents=agents, selection=selection)


class CdrOutput:
    """Build the output as arrays that encode straight to CDR (:mod:`.forecast_cdr`)."""

    agent = OutputAgent
    array = EncodedForecastArray


def prune_forecast_array(msg, config: PruningConfig, head=None,
                         timing: Optional[Timing] = None, output=MessageOutput) -> PruneResult:
    """
    Prune every valid agent of ``msg`` to ``config.num_modes`` modes.

    ``msg`` is a ForecastArray, or anything with its fields (a
    :class:`~wta_pruner.ros.forecast_cdr.DecodedForecastArray`); ``output`` builds the
    result: :class:`MessageOutput` (a ForecastArray) or :class:`CdrOutput` (an
    :class:`~wta_pruner.ros.forecast_cdr.EncodedForecastArray`, for publishing raw).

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
    rejections = []
    errors = []
    groups = {}
    seen_ids = set()
    for index, agent in enumerate(msg.agents):
        reason = check_limits(index, agent.num_modes, agent.num_steps, config.max_agents,
                              config.max_input_modes, config.max_mode_steps)
        if reason is None and agent.agent_id in seen_ids:
            reason = DUPLICATE_AGENT_ID
        seen_ids.add(agent.agent_id)
        if reason is None:  # values are checked per batch below
            positions = float32_values(agent.positions)
            covariances = float32_values(agent.covariances)
            probabilities = float32_values(agent.probabilities)
            reason = check_sizes(agent.num_modes, agent.num_steps, positions, covariances,
                                 probabilities)
        if reason is not None:
            rejections.append((index, reason))
            continue
        key = (agent.num_modes, agent.num_steps, covariances.size > 0)
        groups.setdefault(key, []).append((index, positions, covariances, probabilities,
                                           _pose_values(agent), _step_seconds(agent)))

    batches = []
    for (num_modes, num_steps, has_covariances), members in groups.items():
        positions = np.stack([m[1] for m in members]).reshape(-1, num_modes, num_steps, 2)
        probabilities = np.stack([m[3] for m in members])
        covariances = None
        if has_covariances:
            covariances = np.stack([m[2] for m in members]).reshape(-1, num_modes, num_steps, 3)
        poses = np.array([m[4] for m in members], dtype=np.float64)
        steps = np.array([m[5] for m in members], dtype=np.float64)
        valid = valid_value_rows(positions, covariances, probabilities)
        pose_ok = valid_poses(poses)
        if not (valid & pose_ok).all():
            for row in np.flatnonzero(~(valid & pose_ok)):
                index, *arrays = members[row][:4]
                agent = msg.agents[index]
                reason = (check_forecast(agent.num_modes, agent.num_steps, *arrays)
                          if not valid[row] else INVALID_POSE)
                rejections.append((index, reason))
            valid &= pose_ok
            members = [m for m, ok in zip(members, valid) if ok]
            positions, probabilities = positions[valid], probabilities[valid]
            covariances = None if covariances is None else covariances[valid]
            poses, steps = poses[valid], steps[valid]
        if members:
            batches.append(((num_modes, num_steps, has_covariances), members, positions,
                            probabilities, covariances, poses, steps))

    kept = {}
    outcomes = []
    rescored = not_rescored = rescore_failed = 0
    output_count = config.num_modes
    remaining_values = sum(_output_values(len(b[1]), min(output_count, b[0][0]), b[0][1],
                                          b[0][2]) for b in batches)
    for (num_modes, num_steps, has_covariances), members, positions, probabilities, \
            covariances, poses, steps in batches:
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
                poses, fitting = poses[fitting], fitting[fitting]
                if not members:
                    continue
            not_rescored += int((~fitting).sum())
            if fitting.any():
                probabilities, done = _rescored(head, positions, probabilities, poses,
                                                fitting, errors)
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
        monitor = None
        if plan.method == core_selection.MERGE:
            monitor = MergeMonitor(
                timing.clock, timing.deadline_s,
                timing.costs.predict(STAGE_MERGE_ITERATION, shape, count),
                reserve + (timing.costs.predict(STAGE_MERGE_TAIL, shape, count) or 0.0))
        started = timing.clock()
        failed = False
        try:
            result = core_selection.select(
                positions, probabilities, covariances, method=plan.method,
                num_modes=config.num_modes, nms_distance=config.nms_distance_m,
                merge_max_iterations=config.merge_max_iterations, should_stop=monitor)
        except Exception as error:  # a bug must cost this batch its method, not the node
            errors.append(('select', error))
            failed = True
            try:
                result = core_selection.select(positions, probabilities, covariances,
                                               method=core_selection.GREEDY,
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
                monitor.observe(timing.costs, shape, count, started, selected)
            else:
                timing.costs.observe(plan.method, shape, count, selected - started)
        outcomes.append(BatchOutcome(
            core_selection.GREEDY if failed else plan.method, count, result.iterations,
            result.stopped, plan.fallback or failed, plan.overrun, failed))
        # Nothing non-finite is published: huge but valid inputs can overflow float32.
        finite = finite_rows(result.positions, result.probabilities, result.covariances)
        for row, member in enumerate(members):
            if not finite[row]:
                rejections.append((member[0], NON_FINITE_OUTPUT))
                continue
            source = msg.agents[member[0]]
            kept[member[0]] = output.agent(
                source, result.positions[row], result.probabilities[row],
                None if result.covariances is None else result.covariances[row])
        values = _output_values(count, kept_modes, num_steps, has_covariances)
        timing.costs.observe(STAGE_OUTPUT, (), values, timing.clock() - selected)
        remaining_values -= values

    # Rejections in input order, as a per-agent pass gives them.
    rejections = [(msg.agents[index].agent_id, reason) for index, reason in sorted(rejections)]
    iterations = max((o.iterations for o in outcomes), default=0)
    pruned = output.array(msg.header, [kept[i] for i in sorted(kept)],
                          describe_selection(config, iterations, rescored,
                                             not_rescored + rescore_failed, outcomes))
    return PruneResult(output=pruned, rejections=rejections, agents_in=len(msg.agents),
                       rescored=rescored, not_rescored=not_rescored,
                       rescore_failed=rescore_failed, outcomes=outcomes, errors=errors)


def _rescored(head, positions: np.ndarray, probabilities: np.ndarray, poses: np.ndarray,
              fitting: np.ndarray, errors: list) -> tuple:
    """
    Return the weights with the ``fitting`` rows rescored, and which rows were (N,) bool.

    A row whose new weights are not finite keeps its own, as do all rows when the head
    raises (the error goes to ``errors``).
    """
    from wta_pruner.pruner.em_head import rescore
    done = np.zeros(len(fitting), dtype=bool)
    try:
        new = rescore(head, positions[fitting], probabilities[fitting], poses[fitting, :2],
                      _headings(poses[fitting]))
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


def observe_publish(timing: Timing, result: PruneResult, seconds: float) -> None:
    """Teach the cost model what publishing ``result.output`` took (serialise and send)."""
    values = sum(len(a.positions) + len(a.covariances) + len(a.probabilities)
                 for a in result.output.agents)
    timing.costs.observe(STAGE_PUBLISH, (), values, seconds)
