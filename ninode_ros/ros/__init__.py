"""The ROS 2 room, the only rclpy user besides the plant node: the controller and recorder nodes, playback, the
session tool that runs the nodes as processes, and what they share (environment, parameter tables, domains)."""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'ParameterSpec': 'env', 'run_node': 'env', 'hold_domain': 'env', 'claim_free_domain': 'env',
    'node_executable': 'env', 'Participant': 'env', 'DomainInUse': 'env',
    'ControllerNode': 'controller_node', 'Recorder': 'recorder_node',
    'play': 'playback', 'load_recording': 'playback',
    'SessionProcesses': 'session', 'run_on_domain': 'session',
})
