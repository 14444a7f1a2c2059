"""
The managed (lifecycle) pruner node, for stacks that configure and activate their nodes.

The same topics, parameters, pruning and diagnostics as :mod:`wta_pruner.ros.node`,
under the ROS 2 node lifecycle (``rclpy.lifecycle``):

- configure: declare and check the parameters, load and validate the EM head, create
  the publishers (inactive) and the diagnostics timer; a bad value fails the
  transition with the reason logged, and the node stays unconfigured.
- activate: subscribe to the input and enable the publishers.
- deactivate: unsubscribe and disable the publishers; counters, the cost model and
  the head are kept, so activating again carries on.
- cleanup and shutdown: release the subscription, publishers, timer and head.
"""

import sys
import time

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from wta_pruner.ros.node import NODE_NAME, prepare_process, PrunerNodeCore, run_node


class WtaPrunerLifecycleNode(PrunerNodeCore, LifecycleNode):
    """The pruner as a managed node; ``clock`` (seconds) times every message."""

    def __init__(self, clock=time.perf_counter, **kwargs) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self._init_core(clock)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Check the parameters, load the head, create the (inactive) publishers."""
        try:
            self._setup_parameters()
            self._create_outputs(self.create_lifecycle_publisher)
        except Exception as error:  # a ConfigurationError, or anything: stays unconfigured
            self.get_logger().error(f'configure failed: {error}')
            self._release()
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f'configured: {self._config}')
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the input and enable the publishers."""
        self._create_input()
        self.get_logger().info(self._describe())
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop taking and publishing messages; keep counters, cost model and head."""
        self._destroy_input()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything configure created."""
        self._release()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, from any state."""
        self._release()
        return super().on_shutdown(state)

    def _release(self) -> None:
        for publisher in (self._output, self._markers, self._processing_time):
            if publisher is not None:
                self._managed_entities.discard(publisher)
        self._destroy_input()
        self._destroy_outputs()
        self._head = self._pending_head = None
        self._head_path = ''


def main(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner wta_pruner_lifecycle_node``."""
    prepare_process()
    return run_node(WtaPrunerLifecycleNode, 'wta_pruner_lifecycle_node', args)


if __name__ == '__main__':
    sys.exit(main())
