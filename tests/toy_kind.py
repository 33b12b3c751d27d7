"""A model kind that lives outside kinlearn: what adding a kind takes (this module and one
registry line, ``kinds.KINDS["toy"] = "toy_kind:KIND"``; tests/model/test_kinds.py).

The pose as an affine function of the controls, ``[P; ψ] = W θ + b``: no use as a model,
all a kind needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinlearn.model.kinds import ModelKind
from kinlearn.model.spec import SpecDict
from kinlearn.model.trained import TrainedPoseModel


@dataclass(frozen=True)
class ToySpec(SpecDict):
    n_inputs: int
    kind: str = "toy"

    def tensor_shapes(self) -> dict[str, list[int]]:
        return {"toy.W": [6, self.n_inputs], "toy.b": [6]}


class ToyPoseModel(TrainedPoseModel):
    def __init__(self, spec, weights, *, robot_identity, training_range, meta=None):
        super().__init__(
            spec, robot_identity=robot_identity, training_range=training_range, meta=meta
        )
        self.W = np.asarray(weights["toy.W"], dtype=np.float64)
        self.b = np.asarray(weights["toy.b"], dtype=np.float64)

    def weights(self):
        return {"toy.W": self.W.astype(np.float32), "toy.b": self.b.astype(np.float32)}

    def pose(self, theta):
        th, single = self._check(theta)
        out = th @ self.W.T + self.b
        return out[0] if single else out

    def pose_and_jacobian(self, theta):
        th, single = self._check(theta)
        J = np.broadcast_to(self.W, (len(th), 6, self.spec.n_inputs)).copy()
        pose = th @ self.W.T + self.b
        return (pose[0], J[0]) if single else (pose, J)


class ToyObjective:
    stacks = False

    def make_spec(self, ts, settings):
        return ToySpec(n_inputs=ts.theta.shape[1])

    def make_net(self, spec, *, generator):
        import torch

        net = torch.nn.Linear(spec.n_inputs, 6)
        with torch.no_grad():
            net.weight.normal_(generator=generator)
        return net

    def targets(self, ts, spec, settings):
        import torch

        y = np.concatenate([ts.position, ts.rpy], axis=1)
        return _Rows(torch.as_tensor(ts.theta, dtype=torch.float32), torch.as_tensor(y))

    def loss(self, net, batch, *, weights, rate):
        return ((net(batch.theta) - batch.y.float()) ** 2).sum(-1).mean()

    def validate(self, net, val, *, weights, rate, checkpoint_on):
        v = float(self.loss(net, val, weights=weights, rate=rate))
        return {"val_loss": v}, {"toy": v}

    def parts(self, net):
        return {"toy": [(j, slice(None)) for j in range(len(list(net.parameters())))]}

    def weights(self, net):
        return {
            "toy.W": net.weight.detach().numpy().copy(),
            "toy.b": net.bias.detach().numpy().copy(),
        }

    def fit_meta(self, train_ts, spec, train, settings):
        return {}

    def best_val_loss(self, best):
        v = best.get("toy", math.inf)
        return v if math.isfinite(v) else None


class _Rows:
    def __init__(self, theta, y):
        self.theta, self.y = theta, y

    def __len__(self):
        return len(self.theta)

    def rows(self, index):
        return _Rows(self.theta[index], self.y[index])


KIND = ModelKind(
    name="toy", spec=ToySpec, evaluator=ToyPoseModel, objective="toy_kind:ToyObjective"
)
