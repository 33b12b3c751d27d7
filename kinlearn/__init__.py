"""kinlearn: learn a robot's full SE(3) forward kinematics (AugNet) and drive it with learned IK.

The public API is small: robots come from :func:`kinlearn.hal.registry.open_robot`,
datasets from :mod:`kinlearn.data.dataset`, models from :mod:`kinlearn.model`, and
IK/execution from :mod:`kinlearn.execute.ik` and :mod:`kinlearn.execute.executor`.
"""

__version__ = "0.1.0"
