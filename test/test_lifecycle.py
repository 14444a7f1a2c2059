"""The managed node, driven through change_state and get_state as a lifecycle manager does."""

import time

from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.parameter import Parameter

from wta_pruner.ros.interfaces import DEFAULT_OUTPUT_TOPIC
from wta_pruner.ros.lifecycle_node import WtaPrunerLifecycleNode
from wta_pruner.tooling.processes import start_node, stop_node
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner_msgs.msg import ForecastArray


class Manager:
    """A lifecycle manager's view: the node's two services, called and waited on."""

    def __init__(self, ros, node_name='wta_pruner'):
        self.ros = ros
        self.change = ros.node.create_client(ChangeState, f'/{node_name}/change_state')
        self.get = ros.node.create_client(GetState, f'/{node_name}/get_state')
        assert self.change.wait_for_service(timeout_sec=20.0)
        assert self.get.wait_for_service(timeout_sec=20.0)

    def _call(self, client, request, timeout_s=20.0):
        future = client.call_async(request)
        self.ros.wait_for(future.done, timeout_s, what=f'{client.srv_name} answer')
        return future.result()

    def state(self) -> int:
        return self._call(self.get, GetState.Request()).current_state.id

    def transition(self, transition_id: int, timeout_s=20.0) -> bool:
        request = ChangeState.Request()
        request.transition.id = transition_id
        return self._call(self.change, request, timeout_s).success


def test_the_managed_node_through_its_transitions(ros, ros_context, tmp_path):
    node = ros.add_node(WtaPrunerLifecycleNode(context=ros_context, parameter_overrides=[
        Parameter('selection', value='greedy'), Parameter('num_modes', value=3),
        Parameter('diagnostics_period_s', value=0.2)]))
    manager = Manager(ros)
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    publisher = ros.node.create_publisher(ForecastArray, '/wta_pruner/input/forecasts', 10)
    msg = forecast_message(2, 6, seed=1)

    def input_subscribed():
        return publisher.get_subscription_count() > 0

    assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
    assert ros.node.count_publishers(DEFAULT_OUTPUT_TOPIC) == 0

    # configure: parameters and publishers, no input yet.
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == State.PRIMARY_STATE_INACTIVE
    assert node.config.num_modes == 3
    ros.wait_for(lambda: ros.node.count_publishers(DEFAULT_OUTPUT_TOPIC) == 1,
                 what='the output publisher')
    time.sleep(0.3)
    assert not input_subscribed()

    # activate: subscribed and publishing.
    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert manager.state() == State.PRIMARY_STATE_ACTIVE
    ros.wait_for(input_subscribed, what='the input subscription')
    publisher.publish(msg)
    ros.wait_for(lambda: len(outputs) == 1, what='an output while active')
    assert outputs[0].selection == 'greedy' and outputs[0].agents[0].num_modes == 3

    # deactivate: nothing taken or published; the counts are kept.
    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    assert manager.state() == State.PRIMARY_STATE_INACTIVE
    ros.wait_for(lambda: not input_subscribed(), what='the input unsubscribed')
    publisher.publish(msg)
    time.sleep(0.5)
    assert len(outputs) == 1
    assert node.message_counts() == {'received': 1, 'skipped': 0, 'malformed': 0,
                                     'published': 1}
    # A parameter changed while inactive applies when active again.
    assert all(r.successful for r in node.set_parameters([Parameter('num_modes', value=2)]))

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    ros.wait_for(input_subscribed, what='the input subscription again')
    publisher.publish(msg)
    ros.wait_for(lambda: len(outputs) == 2, what='an output after reactivation')
    assert outputs[1].agents[0].num_modes == 2
    assert node.message_counts()['published'] == 2  # carried on, not reset

    # cleanup: everything released, back to unconfigured.
    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
    ros.wait_for(lambda: ros.node.count_publishers(DEFAULT_OUTPUT_TOPIC) == 0,
                 what='the output publisher released')
    assert not input_subscribed()

    # configure loads the head again: one damaged since it was set fails the transition,
    # and the node stays unconfigured.
    from test_robustness import random_head
    random_head(tmp_path / 'head', num_steps=6)
    (result,) = node.set_parameters([Parameter('em_head_path', value=str(tmp_path / 'head'))])
    assert result.successful
    weights = tmp_path / 'head' / 'weights.npz'
    weights.write_bytes(weights.read_bytes()[:-8])
    assert not manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
    assert ros.node.count_publishers(DEFAULT_OUTPUT_TOPIC) == 0
    assert node.set_parameters([Parameter('em_head_path', value='')])[0].successful
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == State.PRIMARY_STATE_INACTIVE

    # shutdown from inactive: finalized, nothing left.
    assert manager.transition(Transition.TRANSITION_INACTIVE_SHUTDOWN)
    assert manager.state() == State.PRIMARY_STATE_FINALIZED
    ros.wait_for(lambda: ros.node.count_publishers(DEFAULT_OUTPUT_TOPIC) == 0,
                 what='everything released at shutdown')


def test_a_transition_that_does_not_exist_in_the_state_is_answered_false(ros, ros_context):
    node = ros.add_node(WtaPrunerLifecycleNode(context=ros_context))
    manager = Manager(ros)
    # Not from unconfigured: activate, deactivate, an id no state has, the largest id.
    for transition_id in (Transition.TRANSITION_ACTIVATE, Transition.TRANSITION_DEACTIVATE,
                          99, 255):
        assert manager.transition(transition_id, timeout_s=5.0) is False
        assert manager.state() == State.PRIMARY_STATE_UNCONFIGURED
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.transition(Transition.TRANSITION_CONFIGURE, timeout_s=5.0) is False
    assert manager.state() == State.PRIMARY_STATE_INACTIVE
    assert manager.transition(Transition.TRANSITION_INACTIVE_SHUTDOWN)
    assert manager.state() == State.PRIMARY_STATE_FINALIZED
    # Nothing leaves finalized.
    assert manager.transition(Transition.TRANSITION_CONFIGURE, timeout_s=5.0) is False
    assert manager.state() == State.PRIMARY_STATE_FINALIZED
    assert node._refused_transitions == 6


def test_refused_transitions_are_counted_on_diagnostics(ros, ros_context):
    ros.add_node(WtaPrunerLifecycleNode(context=ros_context, parameter_overrides=[
        Parameter('diagnostics_period_s', value=0.1)]))
    manager = Manager(ros)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.transition(Transition.TRANSITION_CONFIGURE, timeout_s=5.0) is False
    assert manager.transition(Transition.TRANSITION_CLEANUP + 40, timeout_s=5.0) is False
    ros.wait_for(lambda: ros.diagnostic_values(diagnostics).get(
        'lifecycle_transitions_refused') == '2', what='2 refused transitions on /diagnostics')


def test_a_transition_id_that_does_not_exist_in_the_state_does_not_end_the_process(
        ros, installed_executable):
    process = start_node({},
                         executable=installed_executable('wta_pruner_lifecycle_node'))
    try:
        manager = Manager(ros)
        # Not from unconfigured: answered, refused; the process goes on.
        assert manager.transition(Transition.TRANSITION_ACTIVATE, timeout_s=5.0) is False
        assert process.poll() is None
        assert manager.transition(Transition.TRANSITION_CONFIGURE)
        assert manager.state() == State.PRIMARY_STATE_INACTIVE
    finally:
        log_text = stop_node(process)
    assert 'refused change_state to transition 3' in log_text
    assert 'Traceback' not in log_text and 'survived' not in log_text


def test_an_inactive_node_reports_ok_and_says_it_is_inactive(ros, ros_context):
    # Inactive by request is not broken: OK, "inactive", lifecycle_state; active and
    # given only bad input, WARN; deactivated again, OK.
    ros.add_node(WtaPrunerLifecycleNode(context=ros_context, parameter_overrides=[
        Parameter('diagnostics_period_s', value=0.1)]))
    manager = Manager(ros)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    publisher = ros.node.create_publisher(ForecastArray, '/wta_pruner/input/forecasts', 10)

    def statuses():
        return [s for d in list(diagnostics) for s in d.status]

    def state_of(status):
        return {kv.key: kv.value for kv in status.values}['lifecycle_state']
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    ros.wait_for(lambda: statuses(), what='a report while inactive')
    inactive = statuses()[-1]
    assert inactive.level == inactive.OK and state_of(inactive) == 'inactive'
    assert inactive.message.startswith('inactive: not taking input')
    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    ros.wait_for(lambda: publisher.get_subscription_count() > 0, what='the input')
    ros.wait_for(lambda: state_of(statuses()[-1]) == 'active', what='an active report')
    assert statuses()[-1].message.startswith('waiting for input')
    deadline = time.monotonic() + 20.0
    while statuses()[-1].level != statuses()[-1].WARN:
        assert time.monotonic() < deadline, 'no WARN for input without output'
        publisher.publish(b'\x00\x01\x00\x00' + b'\xff' * 12)
        time.sleep(0.03)
    assert 'malformed' in statuses()[-1].message
    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    seen = len(statuses())
    ros.wait_for(lambda: len(statuses()) > seen + 1, what='reports after deactivate')
    after = statuses()[seen + 1]
    assert after.level == after.OK and state_of(after) == 'inactive'
    assert after.message.startswith('inactive')
