"""The paper's four MLP cells (AugNet): position, and roll, pitch, yaw as [sin, cos].

``spec`` (architecture, no torch), ``cell`` and ``net`` (torch), ``evaluator`` (numpy, the
:class:`~kinlearn.model.pose_model.PoseModel`), ``objective`` (the loss; torch).
"""

from kinlearn.model.cells.evaluator import LearnedPoseModel
from kinlearn.model.cells.spec import AugNetSpec
from kinlearn.model.kinds import ModelKind

KIND = ModelKind(
    name="cells",
    spec=AugNetSpec,
    evaluator=LearnedPoseModel,
    objective="kinlearn.model.cells.objective:CellsObjective",
)
