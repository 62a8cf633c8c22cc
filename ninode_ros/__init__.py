"""ninode_ros: certified negative imaginary neural ODE controllers for mechanical systems, run on ROS 2.

Subpackages (doors go one way, test/test_architecture.py enforces them):
  interface  every ROS name (nodes, topics, services), once
  model      controllers and certificates: pure JAX, no ROS, no files
  files      controller parameter files
  training   training, baselines, the experiment, offline training and identification
  sessions   recorded sessions: read, write, verify, analyse (no rclpy)
  ros        the nodes, playback and the session tool (rclpy)
  cli        the `ninode` command
The names below are the public API; each is imported on first use.
"""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'init_controller': 'model.controllers', 'ControllerParams': 'model.controllers',
    'certificate': 'model.certificate', 'check_certificate': 'model.certificate',
    'CertificateError': 'model.certificate', 'configure_jax': 'model.jax_config',
    'load_controller': 'files.controller_file', 'save_controller': 'files.controller_file',
    'ControllerFileError': 'files.controller_file',
    'TrainConfig': 'training.engine', 'train': 'training.engine', 'run_experiment': 'training.experiment',
    'read_session': 'sessions.reader', 'verify_commands': 'sessions.verify', 'analyze_session': 'sessions.analysis',
})
