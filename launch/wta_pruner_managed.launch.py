"""
Launch the managed (lifecycle) wta_pruner node; configure and activate it unless told not.

    ros2 launch wta_pruner wta_pruner_managed.launch.py autostart:=false   # for a manager
    ros2 launch wta_pruner wta_pruner_managed.launch.py input_topic:=/prediction/forecasts_64

With ``autostart:=false`` the node waits unconfigured for a lifecycle manager (Nav2's
``lifecycle_manager``, or ``ros2 lifecycle set /wta_pruner configure``).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.events import matches_action
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import LifecycleNode
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition


def generate_launch_description():
    """Describe the managed node, its parameters, topics and the autostart transitions."""
    default_config = os.path.join(get_package_share_directory('wta_pruner'), 'config',
                                  'wta_pruner.yaml')
    node = LifecycleNode(
        package='wta_pruner', executable='wta_pruner_lifecycle_node', name='wta_pruner',
        namespace='', parameters=[LaunchConfiguration('config')],
        remappings=[(LaunchConfiguration('input_remap_from'),
                     LaunchConfiguration('input_topic')),
                    (LaunchConfiguration('output_remap_from'),
                     LaunchConfiguration('output_topic'))],
        output='screen')
    autostart = IfCondition(LaunchConfiguration('autostart'))
    configure = EmitEvent(event=ChangeState(
        lifecycle_node_matcher=matches_action(node),
        transition_id=Transition.TRANSITION_CONFIGURE), condition=autostart)
    activate = RegisterEventHandler(OnStateTransition(
        target_lifecycle_node=node, goal_state='inactive',
        entities=[EmitEvent(event=ChangeState(
            lifecycle_node_matcher=matches_action(node),
            transition_id=Transition.TRANSITION_ACTIVATE))]), condition=autostart)
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value=default_config,
                              description='parameter file'),
        DeclareLaunchArgument('autostart', default_value='true',
                              description='configure and activate at start'),
        # ~/input/forecasts and ~/output/forecasts, or ~/input/objects and
        # ~/output/objects with input_type / output_type predicted_objects.
        DeclareLaunchArgument('input_remap_from', default_value='~/input/forecasts'),
        DeclareLaunchArgument('output_remap_from', default_value='~/output/forecasts'),
        DeclareLaunchArgument('input_topic', default_value='~/input/forecasts'),
        DeclareLaunchArgument('output_topic', default_value='~/output/forecasts'),
        node, activate, configure,
    ])
