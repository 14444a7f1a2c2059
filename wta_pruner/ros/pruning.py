"""
The node's pruning adapter: a ForecastArray in, a pruned ForecastArray out.

Decodes a message (a ForecastArray or the CDR reader's
:class:`~wta_pruner.ros.forecast_cdr.DecodedForecastArray`) into the pipeline's
:class:`~wta_pruner.pruner.pipeline.AgentBatch`, runs
:func:`wta_pruner.pruner.pipeline.prune`, and builds the output from what it keeps,
as messages or as CDR-ready arrays. The output keeps the input header.
"""

from typing import Optional

import numpy as np

from wta_pruner.pruner.budget import STAGE_PUBLISH
from wta_pruner.pruner.pipeline import AgentBatch, prune, PruneResult, PruningConfig, Timing
from wta_pruner.pruner.validation import time_step_seconds
from wta_pruner.ros.conversions import agent_forecast_from_offsets, float32_values, pose_values
from wta_pruner.ros.forecast_cdr import EncodedForecastArray, OutputAgent
from wta_pruner_msgs.msg import ForecastArray


class MessageOutput:
    """Build the output as rclpy messages: AgentForecast agents in a ForecastArray."""

    @staticmethod
    def agent(source, offsets: np.ndarray, probabilities: np.ndarray,
              covariances: Optional[np.ndarray], sources: Optional[np.ndarray] = None):
        """Build one output agent from its input agent and the kept arrays (offsets)."""
        return agent_forecast_from_offsets(source.agent_id, source.agent_type,
                                           source.current_pose, source.time_step, offsets,
                                           probabilities, covariances)

    @staticmethod
    def array(header, agents: list, selection: str):
        """Build the output message."""
        return ForecastArray(header=header, agents=agents, selection=selection)


class CdrOutput:
    """Build the output as arrays that encode straight to CDR (:mod:`.forecast_cdr`)."""

    agent = OutputAgent
    array = EncodedForecastArray


def agent_batch(msg) -> AgentBatch:
    """
    Read a message's agents into the pipeline's arrays (one Python step per agent).

    The pipeline's positions are the messages' offsets from each current_pose.
    """
    agents = msg.agents
    poses = np.array([pose_values(a.current_pose) for a in agents],
                     dtype=np.float64).reshape(-1, 7)
    return AgentBatch(
        agent_ids=[a.agent_id for a in agents], num_modes=[a.num_modes for a in agents],
        num_steps=[a.num_steps for a in agents],
        step_s=np.array([time_step_seconds(a.time_step.sec, a.time_step.nanosec)
                         for a in agents], dtype=np.float64),
        poses=poses, positions=[float32_values(a.offsets) for a in agents],
        covariances=[float32_values(a.covariances) for a in agents],
        probabilities=[float32_values(a.probabilities) for a in agents],
        agent_types=[a.agent_type for a in agents],
        rejections=None)  # the PredictedObjects decoder gives its own batch


def prune_forecast_array(msg, config: PruningConfig, head=None,
                         timing: Optional[Timing] = None, output=MessageOutput) -> PruneResult:
    """
    Prune every valid agent of ``msg`` (:func:`wta_pruner.pruner.pipeline.prune`).

    ``msg`` is a ForecastArray, or anything with its fields (a
    :class:`~wta_pruner.ros.forecast_cdr.DecodedForecastArray`), or a decoded message
    that gives its own ``agent_batch()`` (a
    :class:`~wta_pruner.ros.predicted_objects_cdr.DecodedPredictedObjects`); ``output``
    builds ``result.output``: :class:`MessageOutput` (a ForecastArray), :class:`CdrOutput`
    (an :class:`~wta_pruner.ros.forecast_cdr.EncodedForecastArray`, for publishing raw) or
    :class:`~wta_pruner.ros.predicted_objects_cdr.AutowareOutput` (PredictedObjects
    bytes; its ``id_rejections`` keeps the output UUIDs unique).
    """
    agents = {}

    def emit(index, positions, probabilities, covariances, sources):
        agents[index] = output.agent(msg.agents[index], positions, probabilities, covariances,
                                     sources)
    # A decoder that made the pipeline's arrays itself (PredictedObjects) gives them.
    batch = msg.agent_batch() if hasattr(msg, 'agent_batch') else agent_batch(msg)
    id_rejections = getattr(output, 'id_rejections', None)
    if id_rejections is not None and not hasattr(msg, 'agent_batch'):
        # Output ids that are not the agent ids (UUIDs from hashed ids) must stay unique;
        # beyond max_agents every agent is rejected anyway.
        found = id_rejections(batch.agent_ids[:config.max_agents])
        earlier = batch.rejections or [None] * len(batch)
        batch.rejections = [reason or (found[i] if i < len(found) else None)
                            for i, reason in enumerate(earlier)]
    result = prune(batch, config, head, timing, emit)
    result.output = output.array(msg.header, [agents[i] for i in sorted(agents)],
                                 result.selection)
    return result


def observe_publish(timing: Timing, result: PruneResult, seconds: float) -> None:
    """Teach the cost model what publishing ``result.output`` took (serialise and send)."""
    timing.costs.observe(STAGE_PUBLISH, (), result.values_out, seconds)
