"""The learned pose model: the ``PoseModel`` protocol (``pose_model``), what every trained
model carries (``trained``), the model folder (``folder``: save/load), the registry of model
kinds (``kinds``) and one subpackage per kind (``cells``, ``chain``). Nothing here but the
kinds' ``net``, ``cell`` and ``objective`` modules imports torch.
"""
