"""The files users write and read: controller parameter files (YAML, read by rcl's own parser).

Depends on model/ (a controller file holds a model and its certificate) and plant_sim/ (the plant it was made for).
"""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'ControllerFileError': 'controller_file', 'load_controller': 'controller_file',
    'save_controller': 'controller_file', 'content_hash': 'controller_file', 'controller_document': 'controller_file',
})
