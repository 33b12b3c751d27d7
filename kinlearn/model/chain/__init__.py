"""The chain model: the whole pose as a learned product of per-control matrices.

``spec`` (architecture, no torch), ``net`` (torch), ``evaluator`` (numpy, the
:class:`~kinlearn.model.pose_model.PoseModel`), ``objective`` (the loss; torch).
"""

from kinlearn.model.chain.evaluator import ChainPoseModel
from kinlearn.model.chain.spec import ChainSpec
from kinlearn.model.kinds import ModelKind

KIND = ModelKind(
    name="chain",
    spec=ChainSpec,
    evaluator=ChainPoseModel,
    objective="kinlearn.model.chain.objective:ChainObjective",
)
