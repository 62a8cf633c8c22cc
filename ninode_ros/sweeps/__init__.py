"""Sweeps: many controllers trained as Ray tasks (`ninode sweep`). spec (the grid, validated; no Ray), trial (one
controller, checkpointed; no Ray), driver (Ray tasks, retries, results streamed into the output folder), report
(the summary table and figure). Uses training/ and files/; the only room that imports ray; no ROS."""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'load_spec': 'spec', 'SweepSpec': 'spec', 'Trial': 'spec', 'SweepSpecError': 'spec',
    'run_trial': 'trial',
    'run_sweep': 'driver', 'SweepOutcome': 'driver', 'SweepInterrupted': 'driver',
})
