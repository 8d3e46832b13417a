"""PointNet encoder of the manipulation policy (reference: "per-point 1x1 layers [., 256, 256],
max-pool (128 ch) + mean-pool (128 ch), MLP -> 128-d").

Reading used here (consistent with the reference implementation's "max/mean mix" aggregation):

1. optional ``subtract_mean_coords``: the xyz channels (the first 3) are replaced by ``xyz - mean(xyz)``
   and the cloud mean is appended as 3 extra channels (so absolute position is still available);
2. per-point MLP ``[C(+3), 256, 256]`` (= 1x1 convolutions, implemented as ``nn.Linear`` on the last axis),
   activation after every layer;
3. the 256 per-point channels are split: channels ``[:128]`` are max-pooled over the points and channels
   ``[128:]`` mean-pooled -> 256-d global vector;
4. global MLP ``256 -> 256 -> 128`` with activation after every layer -> 128-d feature.

Input ``[B, P, C]`` -> output ``[B, output_dim]``; invariant to the order of the points.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

__all__ = ["PointNetEncoder"]


def _activation(name: str) -> nn.Module:
    table = {
        "relu": nn.ReLU,
        "elu": nn.ELU,
        "selu": nn.SELU,
        "gelu": nn.GELU,
        "lrelu": nn.LeakyReLU,
        "tanh": nn.Tanh,
        "swish": nn.SiLU,
    }
    if name.lower() not in table:
        raise ValueError(f"unknown activation '{name}'")
    return table[name.lower()]()


def _mlp(in_dim: int, dims: Sequence[int], activation: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for d in dims:
        layers += [nn.Linear(in_dim, int(d)), _activation(activation)]
        in_dim = int(d)
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """Shared-weight per-point MLP + max/mean pooling + global MLP.

    Args:
        in_channels: channels per point ``C`` (e.g. xyz, part mask, affordance, finger flag -> 6).
        point_dims: per-point layer widths (reference ``(256, 256)``).
        max_channels: how many of the last per-point channels are max-pooled (first ones); the rest are
            mean-pooled (reference 128 + 128). ``max_channels == point_dims[-1]`` gives a plain max-pool PointNet.
        global_dims: hidden widths of the global MLP (reference ``(256,)``).
        output_dim: feature size (reference 128).
        activation: activation of every layer (also after the last one).
        subtract_mean_coords: centre xyz (channels 0..2) and append the mean as 3 extra channels.
    """

    output_channels = None  # flat output, mirrors rsl-rl's CNN attribute

    def __init__(
        self,
        in_channels: int,
        point_dims: Sequence[int] = (256, 256),
        max_channels: int = 128,
        global_dims: Sequence[int] = (256,),
        output_dim: int = 128,
        activation: str = "relu",
        subtract_mean_coords: bool = True,
    ) -> None:
        super().__init__()
        if not point_dims:
            raise ValueError("point_dims must not be empty")
        last = int(point_dims[-1])
        if not 0 <= max_channels <= last:
            raise ValueError(f"max_channels must be in [0, {last}]")
        if subtract_mean_coords and in_channels < 3:
            raise ValueError("subtract_mean_coords needs xyz in the first 3 channels")
        self.in_channels = int(in_channels)
        self.subtract_mean_coords = bool(subtract_mean_coords)
        self.max_channels = int(max_channels)
        self.output_dim = int(output_dim)
        self.point_mlp = _mlp(self.in_channels + (3 if subtract_mean_coords else 0), point_dims, activation)
        self.global_mlp = _mlp(last, [*global_dims, output_dim], activation)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``[B, P, C] -> [B, output_dim]``."""
        if self.subtract_mean_coords:
            xyz = points[..., :3]
            mean = xyz.mean(dim=-2, keepdim=True)
            points = torch.cat([xyz - mean, points[..., 3:], mean.expand_as(xyz)], dim=-1)
        feat = self.point_mlp(points)  # [B, P, D]
        k = self.max_channels
        pooled = torch.cat([feat[..., :k].amax(dim=-2), feat[..., k:].mean(dim=-2)], dim=-1)
        return self.global_mlp(pooled)
