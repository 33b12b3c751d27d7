"""One seed's training job: one network, torch's Adam, minibatches of its shuffled rows.

The model kind comes in as its training objective (``objective``: targets, loss,
validation and checkpoint parts of one kind, :mod:`kinlearn.model.kinds`); the loop is
:func:`kinlearn.train.loop.run_training`.
"""

from __future__ import annotations

import math

import torch

from kinlearn.train.loop import Checkpoints


class SingleJob:
    """:class:`~kinlearn.train.loop.TrainingJob` of one seed."""

    def __init__(
        self,
        objective,
        net: torch.nn.Module,
        train,
        val,
        *,
        seed: int,
        settings,
        weights: tuple[float, float, float],
        rate: str,
        generator: torch.Generator,
    ) -> None:
        self.objective, self.net, self.train, self.val = objective, net, train, val
        self.seeds = [seed]
        self.weights, self.rate, self.checkpoint_on = weights, rate, settings.checkpoint_on
        self.generator = generator
        params = list(net.parameters())
        self.opt = torch.optim.Adam(params, lr=settings.lr, foreach=True)
        N = len(train)
        self.bs = min(settings.batch_size, N)
        self.n_rows = [N]
        self.steps_per_epoch = [math.ceil(N / self.bs)]
        self.checkpoints = Checkpoints(params, [objective.parts(net)])
        self._data = None

    def shuffle(self) -> None:
        self._data = self.train.rows(torch.randperm(self.n_rows[0], generator=self.generator))

    def step_rows(self, j: int) -> list[int]:
        N = self.n_rows[0]
        return [max(0, min(self.bs, N - j * self.bs))]

    def step(self, j: int, lrs, active) -> list[float]:
        batch = self._data.rows(slice(j * self.bs, (j + 1) * self.bs))
        for group in self.opt.param_groups:
            group["lr"] = lrs[0]
        loss = self.objective.loss(self.net, batch, weights=self.weights, rate=self.rate)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return [float(loss.detach())]

    def validate(self):
        if self.val is None:
            return [None]
        with torch.no_grad():
            return [
                self.objective.validate(
                    self.net,
                    self.val,
                    weights=self.weights,
                    rate=self.rate,
                    checkpoint_on=self.checkpoint_on,
                )
            ]
