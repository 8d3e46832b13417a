"""Running normalisation of the critic's value targets (``train/run.py --value-norm``).

The reference trains the critic on raw returns with rsl-rl's clipped value loss, whose clip (0.2,
the policy's ``clip_param``) is in value units. pull_drawer's returns are O(1) while nothing opens and
O(100) once drawers do (10 x joint progress, x2 for drawers, every step): session 34's runs logged
value losses of 100-1300 (``Loss/value``), so the clip lets a value move at most 0.2 per update
towards targets that are tens away, and the value loss (x 2.0) dominates the gradient of the
PointNet that actor and critic share.

With a :class:`ValueNormalizer` on the critic (``PointNetModel(value_normalization=True)``) the
critic's head predicts ``(V - mean) / std`` of the returns seen so far, and its forward pass returns
``V`` (denormalised) everywhere rsl-rl uses values (GAE, time-out bootstrapping), so the advantages
keep their scale. :class:`warp_afford.ppo.AffordPPO` updates the statistics with every rollout's
returns and trains the head on normalised targets (values and returns are normalised for the update,
and the clip is then in units of the returns' std). The same idea as rl_games' ``normalize_value`` and
MAPPO's ``ValueNorm`` (cumulative statistics).

A run that trained on raw returns can go on with a normalised critic (``train/run.py --resume ...
--value-norm``): its critic gets a fresh normaliser (mean 0, std 1: the head's outputs are still the
raw values), and at the first statistics update :func:`preserve_outputs` rescales the head's last
layer as PopArt does (van Hasselt et al. 2016), so that the denormalised values stay what they were
and only the units the head learns in change.

Two modes (:data:`VALUE_NORM_MODES`). ``"popart"`` (``--value-norm`` alone) rescales the head at every
statistics update (PopArt's "preserving outputs precisely"), so the head's outputs are always the
current values in the current units and the value error the update sees is ``(R - V) / std``.
``"cumulative"`` rescales only at a conversion: once the statistics move, the head's outputs are the
old values in the old units while the targets use the new ones, so when the returns grow (drawers
start to open) the targets sit several std away until the head catches up. Session 36's CPU probe of
four converted checkpoints (docs/results): value RMSE 0.09-1.0 std with PopArt, 0.17-6.6 cumulative.
"""

from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["ValueNormalizer", "preserve_outputs", "VALUE_NORM_MODES", "value_norm_mode"]

VALUE_NORM_MODES = ("cumulative", "popart")
"""``train/run.py --value-norm MODE``: statistics only, or with PopArt's output-preserving rescale."""


def value_norm_mode(setting) -> str | None:
    """A config's or run_info's value-norm setting as a mode: None (off) for False / None, ``"cumulative"``
    for True (runs before the modes), else the mode itself; anything else is an error naming it."""
    if setting is None or setting is False:
        return None
    if setting is True:
        return "cumulative"
    if setting in VALUE_NORM_MODES:
        return str(setting)
    raise ValueError(f"value normalisation {setting!r}: give one of {', '.join(VALUE_NORM_MODES)} (or False)")


class ValueNormalizer(nn.Module):
    """Cumulative mean and variance of value targets (float64 buffers, saved with the critic)."""

    def __init__(self, eps: float = 1e-8, min_std: float = 1e-2, popart: bool = False) -> None:
        super().__init__()
        self.popart = bool(popart)
        """Rescale the critic's head at every statistics update (mode ``"popart"``), not only at a conversion."""
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        """float64 []: mean of every target seen."""
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        """float64 []: their (population) variance; 1 before the first update."""
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        """float64 []: how many targets the statistics hold."""
        self.eps = float(eps)
        self.min_std = float(min_std)
        """The std never goes below this (returns that are all equal would otherwise divide by ~0)."""
        self.raw = False
        """While True the critic returns its normalised output (set by AffordPPO during an update)."""
        self.preserve_next = False
        """While True the next statistics update rescales the critic's head to keep its outputs (set when a
        raw critic is converted: :meth:`warp_afford.ppo.AffordPPO.load`); not saved (the conversion's first
        update comes before any checkpoint)."""

    @property
    def std(self) -> torch.Tensor:
        """float64 []: ``max(sqrt(var + eps), min_std)``."""
        return torch.sqrt(self.var + self.eps).clamp_min(self.min_std)

    @torch.no_grad()
    def update(self, x: torch.Tensor, world_size: int = 1) -> None:
        """Merge the targets ``x`` (any shape; non-finite entries are an error of the caller) into the
        statistics (Chan et al.'s parallel update). With ``world_size > 1`` the batch's count, sum and
        sum of squares are all-reduced first, so every process holds the same statistics."""
        x = x.detach().reshape(-1).to(torch.float64)
        stats = torch.stack([torch.tensor(float(x.numel()), dtype=torch.float64, device=x.device), x.sum(),
                             (x * x).sum()])
        if world_size > 1:
            torch.distributed.all_reduce(stats, op=torch.distributed.ReduceOp.SUM)
        stats = stats.to(self.count.device)
        n_b = stats[0]
        some = n_b > 0  # an empty batch (on every rank) changes nothing; no host read to find out
        mean_b = stats[1] / n_b.clamp_min(1.0)
        var_b = (stats[2] / n_b.clamp_min(1.0) - mean_b * mean_b).clamp_min(0.0)
        n = self.count + n_b
        delta = mean_b - self.mean
        m2 = self.var * self.count + var_b * n_b + delta * delta * self.count * n_b / n.clamp_min(1.0)
        self.mean.copy_(torch.where(some, self.mean + delta * n_b / n.clamp_min(1.0), self.mean))
        self.var.copy_(torch.where(some, m2 / n.clamp_min(1.0), self.var))
        self.count.copy_(n)

    def normalize(self, v: torch.Tensor) -> torch.Tensor:
        """``(v - mean) / std`` in ``v``'s dtype."""
        return ((v.double() - self.mean) / self.std).to(v.dtype)

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        """``y * std + mean`` (the inverse of :meth:`normalize`), in float32 at least: a bf16 head
        output would lose the returns' digits."""
        dt = torch.promote_types(y.dtype, torch.float32)
        return y.to(dt) * self.std.to(dt) + self.mean.to(dt)

    def extra_repr(self) -> str:
        return (f"count={float(self.count):.0f}, mean={float(self.mean):.4g}, std={float(self.std):.4g}, "
                f"popart={self.popart}")


@torch.no_grad()
def preserve_outputs(linear: nn.Linear, old: tuple[torch.Tensor, torch.Tensor], new: tuple[torch.Tensor, torch.Tensor]) -> None:
    """Rescale ``linear`` (the critic head's last layer, output y) in place so that
    ``y_new * std_new + mean_new == y_old * std_old + mean_old`` for every input (PopArt's
    output-preserving update): ``W <- W * std_old / std_new``, ``b <- (std_old * b + mean_old - mean_new) / std_new``.
    ``old`` and ``new`` are ``(mean, std)`` pairs of 0-d tensors; the arithmetic is float64."""
    (m0, s0), (m1, s1) = (tuple(torch.as_tensor(t, dtype=torch.float64, device=linear.weight.device) for t in pair)
                          for pair in (old, new))
    w = linear.weight.double() * (s0 / s1)
    linear.weight.copy_(w.to(linear.weight.dtype))
    if linear.bias is not None:
        b = (s0 * linear.bias.double() + m0 - m1) / s1
        linear.bias.copy_(b.to(linear.bias.dtype))
    elif not bool(torch.isclose(m0, m1)):
        raise ValueError("preserve_outputs: a head layer without a bias cannot absorb a change of the mean")
