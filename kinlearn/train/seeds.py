"""Several seeds trained as one stack: one batched forward/backward and one
:class:`StackedAdam` step per minibatch for all of them.

Seed ``k`` gets what a single fit with ``seed=k`` does: its own split, normalisation,
init (``Generator().manual_seed(k)``), minibatch order, learning-rate schedule, loss and
checkpoints. Only the arithmetic is shared. Seeds whose training sets differ in size take
their own number of steps per epoch (their own ``ceil(N/batch)``): the stack runs the
largest count, a seed's missing steps are padded rows of weight 0 and that seed's copies
sit the optimiser step out, so its schedule and step count stay its own. Measured
(tools/bench_fit.py stack, 1 thread, 5 seeds, paper-size iiwa14): FFNet and the paper
preset's AugNet ~1.4x faster per seed; the default AugNet (compute-bound) no faster than
separate fits.

A model kind stacks if its training objective says so (``objective.stacks``) and gives
the stack's pieces: ``stack(nets)``, ``stack_targets(parts)``, ``stack_loss``,
``stack_validate``, ``stack_parts`` and ``stack_copies`` (see
:class:`kinlearn.model.cells.objective.CellsObjective`).
"""

from __future__ import annotations

import math

import torch

from kinlearn.train.loop import Checkpoints


class StackedAdam:
    """Adam on stacked parameters ``(copies, …)`` with a learning rate and an on/off per copy.

    The update is elementwise (``torch.optim.Adam``'s, β = (0.9, 0.999), ε = 1e-8), with
    its own step count per copy: a copy that is off in a step keeps its moments and
    count unchanged, exactly as if that step did not exist for it. That lets seeds with
    fewer minibatches per epoch sit out the extra steps of the stack.
    """

    def __init__(self, params: list[torch.Tensor], *, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.b1, self.b2 = betas
        self.eps = eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.t = [torch.zeros(p.shape[0], dtype=torch.float64) for p in self.params]

    @torch.no_grad()
    def step(self, lrs: list[torch.Tensor], active: list[torch.Tensor]) -> None:
        """``lrs[i]``, ``active[i]``: ``(copies,)`` float64 / bool for parameter ``i``."""
        for p, m, v, t, lr, on in zip(
            self.params, self.m, self.v, self.t, lrs, active, strict=True
        ):
            g = p.grad
            shape = (-1,) + (1,) * (p.dim() - 1)
            a = on.to(p.dtype).view(shape)
            m.lerp_(g, (1.0 - self.b1) * a)
            v.lerp_(g * g, (1.0 - self.b2) * a)
            t += on
            tt = torch.where(on, t, torch.ones_like(t))
            step = torch.where(on, lr / (1.0 - self.b1**tt), torch.zeros_like(lr))
            bc2 = torch.sqrt(1.0 - self.b2**tt)
            denom = (v.sqrt() / bc2.to(p.dtype).view(shape)).add_(self.eps)
            p.addcdiv_(m * step.to(p.dtype).view(shape), denom, value=-1.0)


class StackJob:
    """:class:`~kinlearn.train.loop.TrainingJob` of several seeds as one stack."""

    def __init__(
        self,
        objective,
        nets: list[torch.nn.Module],
        train_parts: list,
        val_parts: list,
        *,
        has_val: list[bool],
        seeds: list[int],
        settings,
        weights: tuple[float, float, float],
        rate: str,
        generators: list[torch.Generator],
    ) -> None:
        self.objective = objective
        self.seeds = list(seeds)
        self.weights, self.rate, self.checkpoint_on = weights, rate, settings.checkpoint_on
        self.generators = generators
        self.stack = objective.stack(nets)
        self.train = objective.stack_targets(train_parts)
        self.has_val = list(has_val)
        self.val = None
        if any(self.has_val):
            self.val = objective.stack_targets(val_parts)
        self.params = list(self.stack.parameters())
        self.opt = StackedAdam(self.params)
        self.copies = objective.stack_copies(self.stack)  # per parameter: copies per member
        S = len(seeds)
        Ns = [len(t) for t in train_parts]
        bss = [min(settings.batch_size, n) for n in Ns]
        steps = [math.ceil(n / b) for n, b in zip(Ns, bss, strict=True)]
        S_max, bs_max = max(steps), max(bss)
        self.n_rows, self.steps_per_epoch, self.bs_max = Ns, steps, bs_max
        # The rows of every step of an epoch, per seed: index (S, S_max, bs_max) into
        # its own rows, padded (weight 0) where a seed's batch or epoch is shorter.
        valid = torch.zeros(S, S_max, bs_max, dtype=torch.bool)
        for s in range(S):
            pos = torch.arange(Ns[s])
            valid[s].view(-1)[((pos // bss[s]) * bs_max + pos % bss[s])] = True
        self.counts = valid.sum(-1)  # (S, S_max) rows per seed and step
        self.width = self.counts.max(0).values.tolist()  # columns needed per step
        self.where = valid.view(S, -1)
        self.pad_row = self.train.theta.shape[1] - 1
        self.checkpoints = Checkpoints(self.params, objective.stack_parts(self.stack))
        self._data = None

    def shuffle(self) -> None:
        S = len(self.seeds)
        index = torch.full((S, len(self.width) * self.bs_max), self.pad_row, dtype=torch.long)
        for s in range(S):
            index[s, self.where[s]] = torch.randperm(self.n_rows[s], generator=self.generators[s])
        self._data = self.train.gather(index)

    def step_rows(self, j: int) -> list[int]:
        return self.counts[:, j].tolist()

    def step(self, j: int, lrs, active) -> list[float]:
        lo = j * self.bs_max
        batch = self._data.rows(slice(lo, lo + self.width[j]))
        on = torch.tensor(active, dtype=torch.bool)
        lr = torch.tensor(lrs, dtype=torch.float64)
        total, per_seed = self.objective.stack_loss(
            self.stack, batch, weights=self.weights, rate=self.rate
        )
        for p in self.params:
            p.grad = None
        total.backward()
        self.opt.step(
            [lr.repeat_interleave(k) for k in self.copies],
            [on.repeat_interleave(k) for k in self.copies],
        )
        return per_seed.double().tolist()

    def validate(self):
        if self.val is None:
            return [None] * len(self.seeds)
        with torch.no_grad():
            return self.objective.stack_validate(
                self.stack,
                self.val,
                has_val=self.has_val,
                weights=self.weights,
                rate=self.rate,
                checkpoint_on=self.checkpoint_on,
            )
