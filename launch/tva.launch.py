"""ROS 2 launch file: the tva_ros source, solver and monitor nodes with one parameter file.

    ros2 launch tva_ros tva.launch.py [params_file:=/path/to/params.yaml]
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = 'tva_ros'
EXECUTABLES = ('source', 'solver', 'monitor')


def generate_launch_description() -> LaunchDescription:
    """Declare ``params_file`` and start the three nodes with it."""
    default_params = os.path.join(
        get_package_share_directory(PACKAGE), 'config', 'tva_params.yaml')
    params_file = LaunchConfiguration('params_file')
    nodes = [
        Node(package=PACKAGE, executable=exe, output='screen', emulate_tty=True,
             parameters=[params_file])
        for exe in EXECUTABLES
    ]
    return LaunchDescription([
        DeclareLaunchArgument(
            'params_file', default_value=default_params,
            description='YAML parameter file for the source, solver and monitor nodes'),
        *nodes,
    ])
