"""
The managed (lifecycle) pruner node, for stacks that configure and activate their nodes.

The same topics, parameters, pruning and diagnostics as :mod:`wta_pruner.ros.node`,
under the ROS 2 node lifecycle (``rclpy.lifecycle``):

- configure: declare and check the parameters, load and validate the EM head, create
  the publishers (inactive) and the diagnostics timer; a bad value fails the
  transition with the reason logged, and the node stays unconfigured.
- activate: subscribe to the input and enable the publishers.
- deactivate: unsubscribe and disable the publishers; counters, the cost model and
  the head are kept, so activating again carries on. While inactive, /diagnostics is
  OK and says so (``lifecycle_state`` inactive): stopped by request, not broken.
- cleanup and shutdown: release the subscription, publishers, timer and head.

A ``change_state`` request for a transition that does not exist in the current state
(activate from unconfigured, an id such as 99, anything once finalized) is answered
``success: false``, logged and counted (``lifecycle_transitions_refused``): rclpy's own
service callback raises instead, and the caller would wait out its timeout.
"""

import functools
import sys
import time

from diagnostic_msgs.msg import KeyValue
from lifecycle_msgs.srv import ChangeState
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from wta_pruner.ros.node import PrunerNodeCore
from wta_pruner.ros.parameters import NODE_NAME
from wta_pruner.ros.process import prepare_process, run_node


class WtaPrunerLifecycleNode(PrunerNodeCore, LifecycleNode):
    """The pruner as a managed node; ``clock`` (seconds) times every message."""

    def __init__(self, clock=time.perf_counter, **kwargs) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self._init_core(clock)
        self._refused_transitions = 0
        self._state_label = 'unconfigured'  # what /diagnostics reports as lifecycle_state
        self._answer_every_change_state()

    def _answer_every_change_state(self) -> None:
        # rclpy's change_state callback raises when rcl has no such transition from the
        # current state, and the request is never answered: wrap it to answer false.
        name = f'{self.get_fully_qualified_name()}/change_state'
        for service in self.services:
            if service.srv_type is ChangeState and service.srv_name == name:
                service.callback = functools.partial(self._change_state_or_refuse,
                                                     service.callback)

    def _change_state_or_refuse(self, change_state, request, response):
        try:
            return change_state(request, response)
        except rclpy_implementation.RCLError as error:  # not a transition of this state
            self._refused_transitions += 1
            self.get_logger().warning(
                f'refused change_state to transition {request.transition.id} '
                f'{request.transition.label!r}: not a transition of the current state '
                f'({str(error).splitlines()[0] if str(error) else "rcl error"}; '
                f'{self._refused_transitions} refused so far)')
            response.success = False
            return response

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
        self._state_label = 'inactive'
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the input and enable the publishers."""
        self._create_input()
        self._stats.restart()  # reports without output count from here again
        self._state_label = 'active'
        self.get_logger().info(self._describe())
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop taking and publishing messages; keep counters, cost model and head."""
        self._destroy_input()
        self._state_label = 'inactive'
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything configure created."""
        self._release()
        self._state_label = 'unconfigured'
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, from any state."""
        self._release()
        self._state_label = 'finalized'
        return super().on_shutdown(state)

    def _node_values(self) -> list:
        return super()._node_values() + [KeyValue(key='lifecycle_transitions_refused',
                                                  value=str(self._refused_transitions))]

    def _lifecycle_state(self) -> str:
        return self._state_label

    def _release(self) -> None:
        self._destroy_input()
        # rclpy's public way: the lifecycle publishers leave its managed entities too (a
        # plain one, /diagnostics, is destroyed all the same).
        self._destroy_outputs(self.destroy_lifecycle_publisher)
        self._heads.clear()


def main(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner wta_pruner_lifecycle_node``."""
    prepare_process()
    return run_node(WtaPrunerLifecycleNode, 'wta_pruner_lifecycle_node', args)


if __name__ == '__main__':
    sys.exit(main())
