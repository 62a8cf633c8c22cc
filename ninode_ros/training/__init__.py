"""Training by gradient descent through a differentiable closed loop, baselines, the paper's experiment, offline
training, plant identification from recordings, and controllers on a plant family's members (robustness). Uses
model/, files/ and sessions/ (recordings); no ROS."""
from ninode_ros._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    'TrainConfig': 'engine', 'train': 'engine', 'train_population': 'engine', 'evaluate': 'engine',
    'Plan': 'experiment', 'run_experiment': 'experiment',
    'fine_tune_from_sessions': 'offline', 'OfflineTrainingError': 'offline',
    'identify_sessions': 'identification', 'identify_chain': 'identification',
    'IdentificationError': 'identification',
    'family_metrics': 'robustness',
})
