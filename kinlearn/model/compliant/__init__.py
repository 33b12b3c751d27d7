"""The compliant-chain model: a learned chain at link angles deflected by a learned
compliance times the gradient of a learned potential (gravity sag through elastic joints).

``spec`` (architecture, no torch), ``net`` (torch), ``evaluator`` (numpy, the
:class:`~kinlearn.model.pose_model.PoseModel`), ``objective`` (the loss; torch).
"""

from kinlearn.model.compliant.evaluator import CompliantPoseModel
from kinlearn.model.compliant.spec import CompliantSpec
from kinlearn.model.kinds import ModelKind

KIND = ModelKind(
    name="compliant",
    spec=CompliantSpec,
    evaluator=CompliantPoseModel,
    objective="kinlearn.model.compliant.objective:CompliantObjective",
)
