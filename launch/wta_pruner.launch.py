"""
Launch the wta_pruner node with config/wta_pruner.yaml, remappable from the command line.

    ros2 launch wta_pruner wta_pruner.launch.py \
        input_topic:=/prediction/objects_64 output_topic:=/prediction/objects
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Describe the node, its parameter file and its two forecast topics."""
    default_config = os.path.join(get_package_share_directory('wta_pruner'), 'config',
                                  'wta_pruner.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('config', default_value=default_config,
                              description='parameter file'),
        DeclareLaunchArgument('input_topic', default_value='~/input/forecasts'),
        DeclareLaunchArgument('output_topic', default_value='~/output/forecasts'),
        Node(
            package='wta_pruner', executable='wta_pruner_node', name='wta_pruner',
            parameters=[LaunchConfiguration('config')],
            remappings=[('~/input/forecasts', LaunchConfiguration('input_topic')),
                        ('~/output/forecasts', LaunchConfiguration('output_topic'))],
            output='screen'),
    ])
