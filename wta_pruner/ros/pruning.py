"""
A ForecastArray in, a pruned ForecastArray out: validation, batching, selection.

Agents are validated one by one (:mod:`wta_pruner.core.validation`); the valid ones
are grouped by (K, T, has covariances) and each group goes through
:func:`wta_pruner.core.selection.select` as one batch. The output keeps the input
header and the input order of the agents that were not rejected.
"""

from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from wta_pruner.core import selection as core_selection
from wta_pruner.core.validation import check_forecast, DUPLICATE_AGENT_ID, HEAD_MISMATCH
from wta_pruner.ros.conversions import agent_forecast, float32_values
from wta_pruner_msgs.msg import ForecastArray


@dataclass(frozen=True)
class PruningConfig:
    """Selection settings, as the node's parameters carry them."""

    selection: str = core_selection.MERGE
    num_modes: int = 6
    nms_distance_m: float = 2.5
    merge_max_iterations: int = 10
    strict: bool = False  # reject, rather than pass on unrescored, agents the head does not fit


@dataclass
class PruneResult:
    """The output message and what happened to each input agent."""

    output: ForecastArray
    rejections: List[Tuple[str, str]] = field(default_factory=list)  # (agent_id, reason)
    agents_in: int = 0
    rescored: int = 0  # agents whose weights the EM head replaced
    not_rescored: int = 0  # agents passed on with their own weights: the head did not fit

    @property
    def agents_out(self) -> int:
        """Agents in the output message."""
        return len(self.output.agents)


def describe_selection(config: PruningConfig, iterations: int, rescored: int = 0,
                       not_rescored: int = 0) -> str:
    """Format the output's ``selection`` string: rescoring, method and what it used."""
    if config.selection == core_selection.NMS:
        method = f'nms({config.nms_distance_m:g} m)'
    elif config.selection == core_selection.MERGE:
        method = f'merge({iterations} it)'
    else:
        method = config.selection
    if rescored and not_rescored:
        return f'em(partial: {not_rescored} not rescored)+{method}'
    return f'em+{method}' if rescored else method


def _agent_poses(agents) -> tuple:
    from wta_pruner.ros.conversions import heading_of
    current = np.array([[a.current_pose.position.x, a.current_pose.position.y]
                        for a in agents])
    return current, np.array([heading_of(a.current_pose) for a in agents])


def prune_forecast_array(msg: ForecastArray, config: PruningConfig, head=None) -> PruneResult:
    """
    Prune every valid agent of ``msg`` to ``config.num_modes`` modes.

    With an EM ``head`` (:mod:`wta_pruner.core.em_head`), agents of a K and T the head
    fits are rescored before selection; the others keep their weights, or are rejected
    as ``head_mismatch`` when ``config.strict``.
    """
    rejections = []
    groups = {}
    seen_ids = set()
    for index, agent in enumerate(msg.agents):
        positions = float32_values(agent.positions)
        covariances = float32_values(agent.covariances)
        probabilities = float32_values(agent.probabilities)
        if agent.agent_id in seen_ids:
            reason = DUPLICATE_AGENT_ID
        else:
            reason = check_forecast(agent.num_modes, agent.num_steps, positions, covariances,
                                    probabilities)
        seen_ids.add(agent.agent_id)
        if reason is not None:
            rejections.append((agent.agent_id, reason))
            continue
        key = (agent.num_modes, agent.num_steps, covariances.size > 0)
        groups.setdefault(key, []).append((index, positions, covariances, probabilities))

    kept = {}
    iterations = rescored = not_rescored = 0
    for (num_modes, num_steps, has_covariances), members in groups.items():
        positions = np.stack([m[1] for m in members]).reshape(-1, num_modes, num_steps, 2)
        probabilities = np.stack([m[3] for m in members])
        covariances = None
        if has_covariances:
            covariances = np.stack([m[2] for m in members]).reshape(-1, num_modes, num_steps, 3)
        if head is not None:
            from wta_pruner.core.em_head import check_fits, rescore
            if check_fits(head.config, num_modes, num_steps) is None:
                current, headings = _agent_poses([msg.agents[m[0]] for m in members])
                probabilities = rescore(head, positions, probabilities, current, headings)
                rescored += len(members)
            elif config.strict:
                rejections += [(msg.agents[m[0]].agent_id, HEAD_MISMATCH) for m in members]
                continue
            else:
                not_rescored += len(members)
        result = core_selection.select(
            positions, probabilities, covariances, method=config.selection,
            num_modes=config.num_modes, nms_distance=config.nms_distance_m,
            merge_max_iterations=config.merge_max_iterations)
        iterations = max(iterations, result.iterations)
        for row, (index, *_rest) in enumerate(members):
            source = msg.agents[index]
            kept[index] = agent_forecast(
                source.agent_id, source.agent_type, source.current_pose, source.time_step,
                result.positions[row], result.probabilities[row],
                None if result.covariances is None else result.covariances[row])

    output = ForecastArray(header=msg.header, agents=[kept[i] for i in sorted(kept)],
                           selection=describe_selection(config, iterations, rescored,
                                                        not_rescored))
    return PruneResult(output=output, rejections=rejections, agents_in=len(msg.agents),
                       rescored=rescored, not_rescored=not_rescored)
