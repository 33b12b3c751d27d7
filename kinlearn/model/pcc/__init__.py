"""The piecewise-constant-curvature (PCC) baseline of a tendon-driven continuum robot.

``spec`` (the geometry's shape, no torch), ``arcs`` (the maths: tendon displacements →
bend vectors → arc transforms), ``evaluator`` (numpy, the
:class:`~kinlearn.model.pose_model.PoseModel`), ``fit`` (its free constants by least
squares, scipy; no torch: ``--set architecture=pcc`` trains no network).
"""

from kinlearn.model.kinds import ModelKind
from kinlearn.model.pcc.evaluator import PCCPoseModel
from kinlearn.model.pcc.spec import PCCSpec

KIND = ModelKind(
    name="pcc",
    spec=PCCSpec,
    evaluator=PCCPoseModel,
    objective="kinlearn.model.pcc.fit:PCCObjective",
)
