"""The MLP pose model: one smooth MLP from the controls to ``[P; R]`` (no product structure).

``spec`` (architecture, no torch), ``net`` (torch), ``evaluator`` (numpy, the
:class:`~kinlearn.model.pose_model.PoseModel`), ``objective`` (the chain's loss on
``[P; R]``; torch).
"""

from kinlearn.model.kinds import ModelKind
from kinlearn.model.mlp.evaluator import MLPPoseModel
from kinlearn.model.mlp.spec import MLPSpec

KIND = ModelKind(
    name="mlp",
    spec=MLPSpec,
    evaluator=MLPPoseModel,
    objective="kinlearn.model.mlp.objective:MLPObjective",
)
