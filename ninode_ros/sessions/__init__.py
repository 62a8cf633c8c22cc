"""Recorded sessions (rosbag2-layout MCAP files): schema, CDR, reading, writing, verification, analysis, plots.

Pure Python (mcap, numpy, JAX for the recomputation): no rclpy, so recordings are checked on any machine.
"""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'read_session': 'reader', 'read_raw_messages': 'reader', 'Session': 'reader', 'SessionFileError': 'reader',
    'SessionWriter': 'writer', 'SessionWriteError': 'writer',
    'SessionRecord': 'record', 'session_record': 'record', 'load_session_controller': 'record',
    'check_plant': 'record', 'AnalysisError': 'record',
    'Verification': 'verify', 'verify_commands': 'verify', 'ReplayError': 'verify',
    'analyze_session': 'analysis', 'write_report': 'analysis', 'SessionAnalysis': 'analysis',
})
