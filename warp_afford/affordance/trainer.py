"""Training of the Contact Predictor (CP) on the dynamic ground truth (DGT), paper eq. 2.

Paper eq. 2:  ``CP* = argmin_CP  sum_i  sr_i * || CP(p | P_i) - DGT_i(p) ||_2``  (the norm over the points
``p`` of object ``i``; ``sr_i`` = current success rate on object ``i``).

Loss used here (``loss="mse"``, default): per object the mean squared per-point error
``L_i = mean_p (CP(p) - DGT_i(p))^2`` (the squared norm of eq. 2 divided by N: same per-object minimiser,
smooth gradient at zero error, independent of N). ``loss="l2"`` is the literal eq. 2 norm divided by
sqrt(N) (an RMSE), ``loss="bce"`` binary cross-entropy with the DGT as soft target (computed on logits).

Success weighting: objects with ``sr_i <= 0`` are removed before anything else (they contribute no
gradient and, with batch norm, do not even influence the batch statistics). The remaining weights are
normalised by their mean, ``w_i = sr_i / mean_j(sr_j)``, and a minibatch of objects ``B`` has loss
``mean_{i in B} w_i L_i``; summed over the minibatches of one round this is proportional to eq. 2.

Schedule (reference): once the mean success over *all* objects exceeds ``success_gate`` (0.1),
every call to :meth:`ContactPredictorTrainer.update` runs ``rounds`` passes over the (positive-weight)
objects in random minibatches of ``objects_per_batch`` (22) objects. Each minibatch gets an independent
random per-axis scale in ``scale_aug`` (0.85-1.15) per object, applied about the object's centroid; the
DGT is left unchanged (scores are invariant to the augmentation).

Batch-norm recalibration (``recalibrate_bn=True``, default): the reference net uses batch norm, and after
a few quick optimiser steps its running statistics lag behind the weights, so eval-mode predictions
(:meth:`ContactPredictorTrainer.predict`) can be much worse than train-mode ones. After every update the
running statistics are therefore recomputed (cumulative average, no gradient) from one train-mode forward
pass over the un-augmented clouds of *all* K objects - the clouds the CP is then asked to score. This only
touches the batch-norm buffers, never the parameters.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from .predictor import ContactPredictor

__all__ = ["ContactPredictorTrainer", "affordance_concentration", "mpo_handle_distance", "weighted_dgt_loss"]

_LOSSES = ("mse", "l2", "bce")


def weighted_dgt_loss(
    logits: torch.Tensor, dgt: torch.Tensor, weights: torch.Tensor, loss: str = "mse"
) -> torch.Tensor:
    """Success-weighted per-object DGT loss.

    Args:
        logits: ``[K, N]`` pre-sigmoid CP outputs.
        dgt: ``[K, N]`` dynamic ground truth in [0, 1].
        weights: ``[K]`` per-object weights (already normalised, see module doc).
        loss: ``"mse"`` | ``"l2"`` | ``"bce"``.

    Returns:
        scalar ``mean_i weights_i * L_i``.
    """
    if loss == "bce":
        per_obj = F.binary_cross_entropy_with_logits(logits, dgt, reduction="none").mean(-1)
    else:
        err2 = (torch.sigmoid(logits) - dgt).pow(2).mean(-1)
        per_obj = err2 if loss == "mse" else torch.sqrt(err2 + 1e-12)
    return (weights * per_obj).mean()


def _world() -> int:
    import torch.distributed as dist

    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _all_reduce_mean(tensors) -> None:
    """Average tensors in place across the processes of torch.distributed (no-op for one process)."""
    import torch.distributed as dist

    world = _world()
    if world == 1:
        return
    for t in tensors:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        t /= world


class ContactPredictorTrainer:
    """Success-weighted, gated, augmented training of a :class:`ContactPredictor`.

    Args:
        predictor: the CP network (trained in place).
        lr: Adam learning rate (reference: 1e-4 doors, 1e-3 drawers).
        weight_decay: Adam weight decay (1e-5).
        rounds: passes over the objects per :meth:`update` (reference: 6 doors, 2 drawers).
        objects_per_batch: objects per minibatch (22).
        scale_aug: ``(low, high)`` per-axis scale range, or ``None`` to disable augmentation.
        success_gate: no update unless ``mean(success_rate) > success_gate``.
        loss: ``"mse"`` (default) | ``"l2"`` | ``"bce"`` (see module doc).
        predict_batch_size: objects per forward pass in :meth:`predict`.
        max_grad_norm: optional gradient clipping (reference: none).
        recalibrate_bn: recompute batch-norm running statistics after every update (see module doc).
        seed: seed of the trainer's own CPU generator (minibatch order, augmentation scales).
        precision: ``"fp32"`` (default) or ``"bf16"``: the CP's forward passes under bf16 autocast
            on CUDA (batch norm, the loss and the weights stay float32); on the CPU always float32.
    """

    def __init__(
        self,
        predictor: ContactPredictor,
        lr: float = 1e-4,
        weight_decay: float = 1e-5,
        rounds: int = 6,
        objects_per_batch: int = 22,
        scale_aug: tuple[float, float] | None = (0.85, 1.15),
        success_gate: float = 0.1,
        loss: str = "mse",
        predict_batch_size: int = 64,
        max_grad_norm: float | None = None,
        recalibrate_bn: bool = True,
        seed: int = 0,
        precision: str = "fp32",
    ) -> None:
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        self.precision = precision
        if loss not in _LOSSES:
            raise ValueError(f"loss must be one of {_LOSSES}, got '{loss}'")
        if rounds < 1 or objects_per_batch < 1:
            raise ValueError("rounds and objects_per_batch must be >= 1")
        if scale_aug is not None and not (0 < scale_aug[0] <= scale_aug[1]):
            raise ValueError(f"invalid scale_aug {scale_aug}")
        self.predictor = predictor
        self.lr = float(lr)
        self.weight_decay = float(weight_decay)
        self.rounds = int(rounds)
        self.objects_per_batch = int(objects_per_batch)
        self.scale_aug = None if scale_aug is None else (float(scale_aug[0]), float(scale_aug[1]))
        self.success_gate = float(success_gate)
        self.loss = loss
        self.predict_batch_size = int(predict_batch_size)
        self.max_grad_norm = max_grad_norm
        self.recalibrate_bn = bool(recalibrate_bn)
        self.optimizer = torch.optim.Adam(predictor.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(seed))
        self.num_updates = 0  # calls of update() that trained
        self.num_steps = 0  # optimiser steps

    @property
    def device(self) -> torch.device:
        return next(self.predictor.parameters()).device

    def _autocast(self):
        """bf16 autocast for the CP's forward passes (``precision="bf16"`` on CUDA), else a no-op."""
        if self.precision == "bf16" and self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------------ augmentation
    def augment(self, points: torch.Tensor) -> torch.Tensor:
        """Random per-object, per-axis scaling about the object's centroid. ``[K, N, 3] -> [K, N, 3]`` (new tensor)."""
        if self.scale_aug is None:
            return points.clone()
        lo, hi = self.scale_aug
        k = points.shape[0]
        scale = lo + (hi - lo) * torch.rand(k, 1, 3, generator=self.generator)
        scale = scale.to(device=points.device, dtype=points.dtype)
        centre = points.mean(dim=1, keepdim=True)
        return (points - centre) * scale + centre

    # ------------------------------------------------------------------ training
    def _global_mean(self, sr: torch.Tensor) -> float:
        """Mean success over the objects of every process (each process owns a shard of the objects)."""
        if _world() == 1:
            return float(sr.mean()) if sr.numel() else 0.0
        import torch.distributed as dist

        t = torch.tensor([float(sr.sum()), float(sr.numel())], dtype=torch.float64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return float(t[0] / t[1].clamp(min=1.0))

    def gate_open(self, success_rate: torch.Tensor) -> bool:
        """Whether the mean success over all objects (of all processes) exceeds the gate."""
        return self._gate_passes(self._global_mean(torch.as_tensor(success_rate, dtype=torch.float32).reshape(-1)))

    def _gate_passes(self, mean_success: float) -> bool:
        # Compared in float32, like the success rates themselves.
        f32 = torch.float32
        return bool(torch.tensor(mean_success, dtype=f32) > torch.tensor(self.success_gate, dtype=f32))

    def update(
        self,
        points: torch.Tensor,
        dgt: torch.Tensor,
        success_rate: torch.Tensor,
        features: torch.Tensor | None = None,
    ) -> dict[str, Any]:
        """Train on one snapshot of the DGT.

        Args:
            points: ``[K, N, 3]`` one point cloud per object (object or world frame, as the policy sees it).
            dgt: ``[K, N]`` dynamic ground truth in [0, 1] (per-object normalised, paper eq. 1).
            success_rate: ``[K]`` current success rate per object.
            features: optional ``[K, N, C]`` extra per-point CP inputs (not augmented).

        Returns:
            ``dict(loss=mean minibatch loss (nan if no update), updated=bool, steps=int,
            mean_success=float, objects=int)``; ``objects`` = objects with positive success.
        """
        device = self.device
        sr = torch.as_tensor(success_rate, dtype=torch.float32).detach().cpu().reshape(-1)
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be [K, N, 3], got {tuple(points.shape)}")
        if dgt.shape != points.shape[:2] or sr.shape[0] != points.shape[0]:
            raise ValueError("dgt must be [K, N] and success_rate [K] for points [K, N, 3]")
        mean_sr = self._global_mean(sr)
        result: dict[str, Any] = dict(loss=math.nan, updated=False, steps=0, mean_success=mean_sr, objects=0)
        if not self._gate_passes(mean_sr):
            return result

        distributed = _world() > 1
        if distributed:
            # Every process runs the same number of steps (collective gradient averaging), so objects
            # without success stay in with weight 0 instead of being dropped.
            keep = torch.arange(sr.numel())
            pos = self._global_mean(torch.where(sr > 0, sr, torch.zeros_like(sr)))
            npos = self._global_mean((sr > 0).float())
            weights_all = sr / max(pos / max(npos, 1e-12), 1e-12)
        else:
            keep = torch.nonzero(sr > 0).squeeze(-1)
            if keep.numel() == 0:  # no object has succeeded yet: nothing carries weight
                return result
            weights_all = sr[keep] / sr[keep].mean()
        pts_all = points.detach()[keep.to(points.device)].to(device=device, dtype=torch.float32)
        dgt_all = dgt.detach()[keep.to(dgt.device)].to(device=device, dtype=torch.float32)
        feat_all = None
        if features is not None:
            feat_all = features.detach()[keep.to(features.device)].to(device=device, dtype=torch.float32)
        weights_all = weights_all.to(device)

        was_training = self.predictor.training
        self.predictor.train()
        losses: list[torch.Tensor] = []  # on device: one host read at the end, not one per step
        k = keep.numel()
        for _ in range(self.rounds):
            perm = torch.randperm(k, generator=self.generator)
            for batch in perm.split(self.objects_per_batch):
                b = batch.to(device)
                pts = self.augment(pts_all[b])
                feats = None if feat_all is None else feat_all[b]
                with self._autocast():
                    logits = self.predictor.logits(pts, feats)
                loss = weighted_dgt_loss(logits.float(), dgt_all[b], weights_all[b], self.loss)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if distributed:
                    _all_reduce_mean([p.grad for p in self.predictor.parameters() if p.grad is not None])
                if self.max_grad_norm is not None:
                    nn.utils.clip_grad_norm_(self.predictor.parameters(), self.max_grad_norm)
                self.optimizer.step()
                losses.append(loss.detach())
        if self.recalibrate_bn:
            self.recalibrate_batchnorm(points, features)
        self.predictor.train(was_training)
        self.num_updates += 1
        self.num_steps += len(losses)
        result.update(loss=float(torch.stack(losses).mean()), updated=True, steps=len(losses), objects=k)
        return result

    @torch.no_grad()
    def recalibrate_batchnorm(self, points: torch.Tensor, features: torch.Tensor | None = None) -> None:
        """Recompute the batch-norm running statistics from ``points [K, N, 3]`` (no augmentation, no grad)."""
        bns = [m for m in self.predictor.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        if not bns or points.shape[0] == 0:
            return
        momenta = [m.momentum for m in bns]
        for m in bns:
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the chunks
        was_training = self.predictor.training
        self.predictor.train()
        device = self.device
        try:
            for start in range(0, points.shape[0], self.objects_per_batch):
                sl = slice(start, start + self.objects_per_batch)
                pts = points[sl].detach().to(device=device, dtype=torch.float32)
                feats = None if features is None else features[sl].detach().to(device=device, dtype=torch.float32)
                with self._autocast():
                    self.predictor.logits(pts, feats)
        finally:
            for m, mom in zip(bns, momenta):
                m.momentum = mom
            self.predictor.train(was_training)
        # Every process saw only its own objects: average the statistics so all CPs stay identical.
        _all_reduce_mean([b for m in bns for b in (m.running_mean, m.running_var) if b is not None])

    @torch.no_grad()
    def predict(self, points: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Scores ``[K, N]`` in (0, 1) for ``points [K, N, 3]`` (eval mode, no grad, chunked over objects)."""
        was_training = self.predictor.training
        self.predictor.eval()
        try:
            device = self.device
            out = []
            for start in range(0, points.shape[0], self.predict_batch_size):
                sl = slice(start, start + self.predict_batch_size)
                pts = points[sl].to(device=device, dtype=torch.float32)
                feats = None if features is None else features[sl].to(device=device, dtype=torch.float32)
                with self._autocast():
                    logits = self.predictor.logits(pts, feats)
                out.append(torch.sigmoid(logits.float()))  # float32 scores (the MPO selects within 0.1 of the max)
            scores = torch.cat(out, dim=0) if out else points.new_zeros(points.shape[:2])
        finally:
            self.predictor.train(was_training)
        return scores.to(points.device)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Predictor weights, optimiser state, counters and the trainer's RNG state."""
        return {
            "predictor": self.predictor.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "num_updates": self.num_updates,
            "num_steps": self.num_steps,
            "generator": self.generator.get_state(),
            "config": dict(
                lr=self.lr,
                weight_decay=self.weight_decay,
                rounds=self.rounds,
                objects_per_batch=self.objects_per_batch,
                scale_aug=self.scale_aug,
                success_gate=self.success_gate,
                loss=self.loss,
                recalibrate_bn=self.recalibrate_bn,
                precision=self.precision,
            ),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.predictor.load_state_dict(state["predictor"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state.get("num_updates", 0))
        self.num_steps = int(state.get("num_steps", 0))
        if "generator" in state:
            self.generator.set_state(state["generator"].cpu())


def affordance_concentration(
    points: torch.Tensor, scores: torch.Tensor, handle_center: torch.Tensor,
    handle_half_extents: torch.Tensor | None = None, radius: float = 0.05,
) -> torch.Tensor:
    """Share of the affordance mass within ``radius`` of the annotated handle (of its box).

    Args:
        points: ``[K, N, 3]``, in the frame of the handle box (the part frame).
        scores: ``[K, N]`` non-negative scores.
        handle_center: ``[K, 3]``: the box centre.
        handle_half_extents: ``[K, 3]``: the box half extents along the frame's axes (None or 0: the
            centre point only).
        radius: 0.05 m.

    Returns:
        ``[K]`` in [0, 1]: ``sum(scores[dist(p, box) <= r]) / sum(scores)`` (0 where all scores are
        0), ``dist(p, box) = |max(|p - c| - h, 0)|`` (0 inside the box).
    """
    near = _box_distance(points, handle_center.unsqueeze(1),
                         None if handle_half_extents is None else handle_half_extents.unsqueeze(1)) <= radius
    s = scores.clamp_min(0)
    total = s.sum(-1)
    inside = (s * near).sum(-1)
    return torch.where(total > 0, inside / total.clamp_min(1e-12), torch.zeros_like(total))


def mpo_handle_distance(
    points: torch.Tensor, scores: torch.Tensor, handle_center: torch.Tensor,
    handle_half_extents: torch.Tensor | None = None, delta: float = 0.1,
) -> torch.Tensor:
    """Distance from each object's max-affordance point (MPO) to its annotated handle box [m].

    The MPO is the one the policy sees and the MPR pulls the hand to: the mean of the points whose
    score is within ``delta`` of the object's maximum (RLAfford: 0.1). A constant map selects every
    point, so the MPO is the cloud's centroid (the untrained CP's map, whose scores are all equal).

    Args:
        points: ``[K, N, 3]``, in the frame of the handle box (the part frame, closed pose).
        scores: ``[K, N]``.
        handle_center: ``[K, 3]``: the box centre.
        handle_half_extents: ``[K, 3]``: the box half extents along the frame's axes (None or 0: the
            centre point only).
        delta: the selection's margin below the maximum (0.1).

    Returns:
        ``[K]``: ``|max(|mpo - c| - h, 0)|`` (0 inside the box).
    """
    from ..kernels import max_affordance_point

    if points.shape[1] == 0:
        raise ValueError("mpo_handle_distance: the clouds have no points")
    mpo = max_affordance_point(points, scores, delta=delta)  # [K, 3], the MPO the env computes
    return _box_distance(mpo, handle_center, handle_half_extents)


def _box_distance(p: torch.Tensor, center: torch.Tensor, half_extents: torch.Tensor | None) -> torch.Tensor:
    """``|max(|p - c| - h, 0)|`` over the last axis: the distance to an axis-aligned box (0 inside;
    ``half_extents`` None: to its centre). Shapes broadcast."""
    gap = (p - center).abs()
    if half_extents is not None:
        gap = (gap - half_extents).clamp_min(0)
    return gap.norm(dim=-1)
