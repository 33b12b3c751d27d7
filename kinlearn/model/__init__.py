"""The learned pose model: the PoseModel protocol, the model folder, the model kinds."""
