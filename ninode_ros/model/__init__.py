"""The certified controllers: layers, model families, the one controller interface, certificates, integrators, and
the sampled-data closed loop with a plant_sim plant.

Pure functions over parameter pytrees (JAX, float64); no ROS, no files. Imports nothing of the other subpackages.
"""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    # the controller interface every family implements (controllers.py)
    'ControllerParams': 'controllers', 'PreparedController': 'controllers', 'init_controller': 'controllers',
    'make_config': 'controllers', 'config_dict': 'controllers', 'prepare': 'controllers',
    'initial_state': 'controllers', 'step': 'controllers', 'output': 'controllers', 'storage': 'controllers',
    'vector_field': 'controllers', 'compile_tick': 'controllers',
    # certificates (certificate.py)
    'Certificate': 'certificate', 'CertificateError': 'certificate',
    'check_certificate': 'certificate', 'describe': 'certificate', 'CERTIFIED_FAMILIES': 'certificate',
    # the closed loop's storage function (certified_loop.py) and the cost J every comparison uses (objective.py)
    'lyapunov': 'certified_loop', 'Trajectory': 'objective', 'cost': 'objective', 'q_final_ratio': 'objective',
    # the sampled-data closed loop the plant node runs, as one jitted scan (closed_loop.py)
    'simulate': 'closed_loop', 'rollout': 'closed_loop',
    # float64 JAX for every entry point (jax_config.py)
    'configure_jax': 'jax_config',
})
