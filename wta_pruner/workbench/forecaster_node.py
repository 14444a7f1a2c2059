"""
The online reference forecaster: observed tracks in, K-mode forecasts out.

Subscribes to ``AgentStateArray`` on ``tracks_topic`` (default ``/tracks``), keeps the
last H observations of every agent, and for each message forecasts every agent whose
last H observations are one model step apart, publishing one ``ForecastArray`` on
``forecasts_topic`` (default: the pruner's input) with the track message's header. So
tracks -> forecaster -> pruner -> planner runs live from a replayed track log. A track
message in which no agent has a full history gives no forecast message.
"""

from collections import deque
import sys

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node
from std_msgs.msg import Header

from wta_pruner.ros.conversions import agent_state_positions, duration_from_ns, stamp_to_ns
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC, forecast_qos
from wta_pruner.ros.parameters import ConfigurationError
from wta_pruner.ros.process import run_node
from wta_pruner.tooling.log_data import DEFAULT_TRACK_TOPIC
from wta_pruner.workbench.forecast_log import forecast_agents
from wta_pruner.workbench.forecaster import CheckpointError, load_model
from wta_pruner_msgs.msg import AgentStateArray, ForecastArray

STEP_TOLERANCE = 0.25  # fraction of the model step two observations may be off by
# Track messages are small and every one extends a history: a queue of them, so that a
# forecast that takes longer than a track period (a loaded machine) loses none.
TRACKS_QUEUE_DEPTH = 100


class ForecasterNode(Node):
    """Forecasts every agent with a full, evenly spaced history at each track message."""

    def __init__(self, **kwargs) -> None:
        super().__init__('wta_forecaster', **kwargs)
        text = ParameterType.PARAMETER_STRING
        self.declare_parameter('model_path', '', ParameterDescriptor(
            description='Folder written by wta_pruner train-forecaster.', type=text,
            read_only=True))
        self.declare_parameter('tracks_topic', DEFAULT_TRACK_TOPIC, ParameterDescriptor(
            description='AgentStateArray topic to forecast from.', type=text, read_only=True))
        self.declare_parameter('forecasts_topic', DEFAULT_INPUT_TOPIC, ParameterDescriptor(
            description='ForecastArray topic to publish on.', type=text, read_only=True))
        self.declare_parameter('qos_depth', 1, ParameterDescriptor(
            description='Keep-last depth of the forecast publication.',
            type=ParameterType.PARAMETER_INTEGER, read_only=True))
        path = self.get_parameter('model_path').value
        if not path:
            raise ConfigurationError('parameter model_path is required')
        try:
            self._model = load_model(path)
        except CheckpointError as error:
            raise ConfigurationError(str(error)) from None
        config = self._model.config
        self._step_ns = int(round(config.step_s * 1e9))
        self._histories = {}
        self.forecasts_published = 0
        self.agents_skipped = 0
        self._publisher = self.create_publisher(
            ForecastArray, self.get_parameter('forecasts_topic').value,
            forecast_qos(max(1, self.get_parameter('qos_depth').value)))
        self.create_subscription(AgentStateArray, self.get_parameter('tracks_topic').value,
                                 self._on_tracks, forecast_qos(TRACKS_QUEUE_DEPTH))
        self.get_logger().info(
            f'forecasting {config.num_modes} modes x {config.future_steps} steps of '
            f'{config.step_s:g} s from {config.history_steps} observations ({path})')

    def _on_tracks(self, msg: AgentStateArray) -> None:
        config = self._model.config
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            positions = agent_state_positions(msg)
        except ValueError as error:
            self.get_logger().warning(f'ignored a track message: {error}',
                                      throttle_duration_sec=2.0)
            return
        types = np.frombuffer(bytes(msg.agent_types), dtype=np.uint8)
        ready = []
        for index, agent_id in enumerate(msg.agent_ids):
            history = self._histories.setdefault(agent_id,
                                                 deque(maxlen=config.history_steps))
            history.append((stamp, positions[index, 0], positions[index, 1]))
            stamps = np.array([entry[0] for entry in history])
            if len(history) == config.history_steps and np.all(
                    np.abs(np.diff(stamps) - self._step_ns) <= STEP_TOLERANCE * self._step_ns):
                agent_type = int(types[index]) if types.size == len(msg.agent_ids) else 0
                ready.append((agent_id, agent_type, np.array([e[1:] for e in history])))
            else:
                self.agents_skipped += 1
        horizon = stamp - config.history_steps * self._step_ns
        for agent_id in [a for a, h in self._histories.items() if h[-1][0] < horizon]:
            del self._histories[agent_id]
        if not ready:
            return  # as in logs written offline: no forecast message without agents
        out = ForecastArray(header=Header(stamp=msg.header.stamp,
                                          frame_id=msg.header.frame_id))
        out.agents = forecast_agents(self._model, [entry[0] for entry in ready],
                                     [entry[1] for entry in ready],
                                     np.stack([entry[2] for entry in ready]),
                                     duration_from_ns(self._step_ns))
        self._publisher.publish(out)
        self.forecasts_published += 1


def main(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner forecaster_node``."""
    return run_node(ForecasterNode, 'forecaster_node', args)


if __name__ == '__main__':
    sys.exit(main())
