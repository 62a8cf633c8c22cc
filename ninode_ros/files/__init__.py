"""The files users write and read: controller parameter files (YAML, read by rcl's own parser), and what the
controller node decides from them before it starts (controller_setup).

Depends on model/ (a controller file holds a model and its certificate) and plant_sim/ (the plant it was made for).
"""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'ControllerFileError': 'controller_file', 'load_controller': 'controller_file',
    'save_controller': 'controller_file', 'content_hash': 'controller_file', 'controller_document': 'controller_file',
    # the function controller_setup is not listed: its name is its submodule's, which the import system binds on
    # this package once the submodule loads (so the name would be the function once, then the module); import it
    # from ninode_ros.files.controller_setup
    'ControllerSettings': 'controller_setup', 'ControllerSetup': 'controller_setup',
    'ControllerSetupError': 'controller_setup',
})
