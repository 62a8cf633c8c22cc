"""Closed loop on a ROS 2 install with `launch`/`launch_ros`: plant, controller and (optionally) recorder.

    ros2 launch ninode_ros closed_loop.launch.py controller_params:=/path/to/controller.yaml \\
        [plant_params:=...] [mode:=lockstep] [duration:=10.0] [record:=true] [output:=sessions/run.mcap] \
        [wait_for_controller:=true]

The same three nodes, parameters and topics as `ninode session` (ninode_ros/session.py), which is the tested way to
run a session from a pip/venv install (no `launch` package there). The plant stops after `duration` sim seconds
(0 = run until Ctrl-C) and its exit ends the launch. The plant takes no step before the controller reports ready
(wait_for_controller, default true: compiled, plant report matched, its topics matched; the plant's parameter of the
same name), so a realtime run does not start open loop; wait_for_controller:=false gives the old start (the plant
steps at once, zero force until the controller's first command). The recorder may still miss the first messages --
`ninode session` also waits for the recorder. Ctrl-C (launch sends SIGINT, maybe twice) stops every node cleanly.

This file imports without `launch` installed (the package's tests byte-compile and import it);
generate_launch_description() then raises an ImportError saying what is missing.
"""
try:
    from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
    from launch.conditions import IfCondition
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
    from launch_ros.actions import Node
    from launch_ros.substitutions import FindPackageShare

    from launch import LaunchDescription
    LAUNCH_IMPORT_ERROR = None
except ImportError as error:  # a pip/venv install: use `ninode session`
    LAUNCH_IMPORT_ERROR = error

PACKAGE = 'ninode_ros'


def generate_launch_description():
    if LAUNCH_IMPORT_ERROR is not None:
        raise ImportError(f'closed_loop.launch.py needs the ROS 2 packages launch and launch_ros '
                          f'({LAUNCH_IMPORT_ERROR}); without them run `ninode session`') from LAUNCH_IMPORT_ERROR
    plant_params = LaunchConfiguration('plant_params')
    controller_params = LaunchConfiguration('controller_params')
    mode = LaunchConfiguration('mode')
    duration = LaunchConfiguration('duration')
    plant = Node(package=PACKAGE, executable='plant', name='plant', output='screen',
                 parameters=[plant_params, {'mode': mode, 'duration': duration,
                                            'wait_for_controller': LaunchConfiguration('wait_for_controller')}])
    controller = Node(package=PACKAGE, executable='controller', name='ninode_controller', output='screen',
                      parameters=[controller_params, {'controller_file': controller_params,
                                                      'plant_params_file': plant_params, 'mode': mode}])
    recorder = Node(package=PACKAGE, executable='recorder', name='recorder', output='screen',
                    condition=IfCondition(LaunchConfiguration('record')),
                    parameters=[{'output': LaunchConfiguration('output'), 'plant_params_file': plant_params,
                                 'controller_params_file': controller_params}])
    return LaunchDescription([
        DeclareLaunchArgument('controller_params', description='controller parameter file (save_controller)'),
        DeclareLaunchArgument('plant_params', default_value=PathJoinSubstitution(
            [FindPackageShare(PACKAGE), 'params', 'plant_3mass.yaml']), description='plant parameter file'),
        DeclareLaunchArgument('mode', default_value='realtime', description='realtime | lockstep'),
        DeclareLaunchArgument('duration', default_value='0.0', description='sim seconds; 0.0 = until Ctrl-C'),
        DeclareLaunchArgument('wait_for_controller', default_value='true',
                              description='the plant takes no step before the controller reports ready'),
        DeclareLaunchArgument('record', default_value='true', description='start the MCAP recorder'),
        DeclareLaunchArgument('output', default_value='', description='recording path (default: sessions/...)'),
        recorder,
        controller,
        plant,
        RegisterEventHandler(OnProcessExit(target_action=plant, on_exit=[EmitEvent(event=Shutdown())])),
    ])
