"""kinlearn: learn a robot's full SE(3) forward kinematics (AugNet) and drive it with learned IK.

The public API is small: robots come from :func:`kinlearn.registry.open_robot`,
datasets from :mod:`kinlearn.dataset`, models from :mod:`kinlearn.model`, and
IK/execution from :mod:`kinlearn.ik` and :mod:`kinlearn.executor`.
"""

__version__ = "0.1.0"
