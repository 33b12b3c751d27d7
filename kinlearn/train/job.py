"""One seed's training job: one network and its step rule.

The model kind comes in as its training objective (``objective``: targets, loss,
validation and checkpoint parts of one kind, :mod:`kinlearn.model.kinds`); the loop is
:func:`kinlearn.train.loop.run_training` (checkpoints and divergence checks are its).

Step rules (``settings.optimizer``):

- ``"adam"``: torch's Adam on minibatches of the shuffled rows, the learning rate from
  the loop's schedule;
- ``"lbfgs"``: full-batch L-BFGS (torch's, ``history_size = settings.lbfgs_history``, a
  strong-Wolfe line search, unit trial step): one epoch of the loop is
  ``settings.lbfgs_iterations`` L-BFGS iterations over all rows (its memory carries over
  from epoch to epoch); the schedule's learning rate is not used. A curvature model of a
  small smooth least-squares problem (the chain: hundreds of parameters) can take far
  fewer passes over the data than Adam's noisy steps.
- ``"lm"``: a short Adam warm start, then Levenberg–Marquardt (:mod:`kinlearn.train.lm`,
  for a kind whose objective gives its residuals): the first ``settings.lm_adam_epochs``
  epochs are Adam's (the learning-rate schedule runs over those epochs only), every later
  epoch is one LM iteration over all rows (one step; the other steps of the epoch have no
  rows). The loss is the same; only the step differs.

A kind whose objective has ``progress(net, fraction)`` is told before each step how far
its member's training has come (steps done / ``epochs × steps per epoch``), e.g. to switch
a part of its model on late (:mod:`kinlearn.model.compliant.objective`).
"""

from __future__ import annotations

import math

import torch

from kinlearn.train.lm import StackedLevenbergMarquardt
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
        N = len(train)
        self.rule = settings.optimizer
        if self.rule == "lbfgs":
            self.opt = torch.optim.LBFGS(
                params,
                lr=1.0,
                max_iter=settings.lbfgs_iterations,
                history_size=settings.lbfgs_history,
                line_search_fn="strong_wolfe",
                tolerance_grad=0.0,
                tolerance_change=0.0,
            )
            self.bs = N
        else:
            self.opt = torch.optim.Adam(params, lr=settings.lr, foreach=True)
            self.bs = min(settings.batch_size, N)
        self.n_rows = [N]
        self.steps_per_epoch = [math.ceil(N / self.bs)]
        self.schedule_steps = [settings.epochs * self.steps_per_epoch[0]]
        self.epoch, self.adam_epochs, self.lm = 0, settings.epochs, None
        if self.rule == "lm":
            self.lm = least_squares(objective, [net], settings, weights, rate, [generator])
            self.adam_epochs = min(settings.lm_adam_epochs, settings.epochs)
            self.schedule_steps = [max(1, self.adam_epochs * self.steps_per_epoch[0])]
        self.checkpoints = Checkpoints(params, [objective.parts(net)])
        self._data = None
        self._progress = getattr(objective, "progress", None)
        self._done, self._total = 0, max(1, settings.epochs * self.steps_per_epoch[0])

    @property
    def polishing(self) -> bool:
        """In the LM phase of ``optimizer="lm"`` (one LM iteration per epoch)."""
        return self.lm is not None and self.epoch > self.adam_epochs

    def shuffle(self) -> None:
        self.epoch += 1
        if self.rule == "lbfgs" or self.polishing:  # full batch: the order does not matter
            self._data = self.train
            return
        self._data = self.train.rows(torch.randperm(self.n_rows[0], generator=self.generator))

    def step_rows(self, j: int) -> list[int]:
        N = self.n_rows[0]
        if self.polishing:
            return [N if j == 0 else 0]
        return [max(0, min(self.bs, N - j * self.bs))]

    def step(self, j: int, lrs, active) -> list[float]:
        if self._progress is not None:
            self._progress(self.net, self._done / self._total)
        self._done += 1
        if self.rule == "lbfgs":
            return [self._lbfgs_step()]
        if self.polishing:
            return self.lm.step([self.train], [j == 0 and active[0]])
        batch = self._data.rows(slice(j * self.bs, (j + 1) * self.bs))
        for group in self.opt.param_groups:
            group["lr"] = lrs[0]
        loss = self.objective.loss(self.net, batch, weights=self.weights, rate=self.rate)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return [float(loss.detach())]

    def _lbfgs_step(self) -> float:
        def closure():
            self.opt.zero_grad(set_to_none=True)
            loss = self.objective.loss(self.net, self._data, weights=self.weights, rate=self.rate)
            loss.backward()
            return loss

        loss = self.opt.step(closure)  # the loss before the step
        return float(loss.detach())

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


def least_squares(objective, nets, settings, weights, rate, generators):
    """The LM step rule for ``nets`` (one architecture; the kind's objective gives
    ``residuals``, checked by :func:`kinlearn.train.fitting._prepare`)."""
    return StackedLevenbergMarquardt(
        objective,
        nets,
        weights=weights,
        rate=rate,
        hessian_rows=settings.lm_rows,
        generators=generators,
    )
