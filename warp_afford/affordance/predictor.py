"""Contact Predictor (CP): a PointNet++ SSG segmentation network in plain PyTorch.

The CP maps a point cloud ``[B, N, 3]`` (optionally with extra per-point features ``[B, N, C]``) to one
affordance score per point in ``(0, 1)`` (paper, "Visual Affordance Module"):

    4 set-abstraction (SA) layers   npoint 1024/256/64/16, radius 0.1/0.2/0.4/0.8, nsample 32,
                                    shared MLPs [32,32,64] [64,64,128] [128,128,256] [256,256,512]
    4 feature-propagation (FP) layers  [256,256] [256,256] [256,128] [128,128,128]  -> 128-d per point
    head                            Linear 128 -> LeakyReLU -> Linear 1 -> sigmoid

No compiled extension is needed: farthest point sampling (FPS) and ball query have torch implementations
here (:func:`farthest_point_sample_torch`, :func:`ball_query_torch`). Both are pluggable through the
constructor (``fps_fn``, ``ball_query_fn``). With ``use_warp_kernels=True`` (default) the Warp kernel
``warp_afford.kernels.farthest_point_sample(points [B,N,3], num_samples) -> int32 [B,num_samples]`` is
imported lazily (first call) and used on any device; if it is missing, or raises, the torch version is used
instead (with a warning when it raised). Both start at point 0 and give the same samples.

Small clouds: every SA layer samples ``min(npoint, points of the previous level)`` centroids and groups
``min(nsample, points of the previous level)`` neighbours, so the network runs for any N >= 1
(tests use N = 256..1024). :meth:`ContactPredictorConfig.small` is a narrow variant for CPU tests.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, replace
from typing import Callable, Sequence

import torch
import torch.nn as nn

__all__ = [
    "BallQueryFn",
    "ContactPredictor",
    "ContactPredictorConfig",
    "FPSFn",
    "FeaturePropagation",
    "SetAbstraction",
    "KNNFn",
    "ball_query_torch",
    "farthest_point_sample_torch",
    "index_points",
    "square_distance",
    "three_nn_torch",
]

FPSFn = Callable[[torch.Tensor, int], torch.Tensor]
"""``fps(xyz [B, N, 3], num_samples) -> indices [B, num_samples]`` (any integer dtype)."""

BallQueryFn = Callable[[float, int, torch.Tensor, torch.Tensor], torch.Tensor]
"""``ball_query(radius, nsample, xyz [B, N, 3], centers [B, S, 3]) -> indices [B, S, nsample]``."""


# --------------------------------------------------------------------------------------------------
# Geometry helpers (torch reference implementations)
# --------------------------------------------------------------------------------------------------


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances ``[B, S, N]`` between ``a [B, S, 3]`` and ``b [B, N, 3]`` (clamped >= 0)."""
    d = (a * a).sum(-1, keepdim=True) + (b * b).sum(-1).unsqueeze(1) - 2.0 * torch.bmm(a, b.transpose(1, 2))
    return d.clamp_min_(0.0)


def index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather ``points [B, N, C]`` at ``idx [B, ...]`` -> ``[B, ..., C]``."""
    batch, channels = points.shape[0], points.shape[-1]
    flat = idx.reshape(batch, -1).long()
    out = torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, channels))
    return out.reshape(*idx.shape, channels)


@torch.no_grad()
def farthest_point_sample_torch(xyz: torch.Tensor, num_samples: int) -> torch.Tensor:
    """Farthest point sampling, deterministic: starts at point 0, ties go to the lowest index.

    Args:
        xyz: ``[B, N, 3]`` points.
        num_samples: number of samples ``S <= N``.

    Returns:
        ``[B, S]`` int64 indices; ``out[:, 0] == 0``.
    """
    batch, n, _ = xyz.shape
    if num_samples > n:
        raise ValueError(f"cannot sample {num_samples} of {n} points")
    if num_samples == n:
        # Every point is taken; FPS order is irrelevant for the set (and the next level starts at point 0 too).
        return torch.arange(n, device=xyz.device).unsqueeze(0).expand(batch, n).contiguous()
    xyz = xyz.float()
    out = torch.zeros(batch, num_samples, dtype=torch.long, device=xyz.device)
    min_dist = torch.full((batch, n), float("inf"), device=xyz.device)
    farthest = torch.zeros(batch, dtype=torch.long, device=xyz.device)
    rows = torch.arange(batch, device=xyz.device)
    for i in range(num_samples):
        out[:, i] = farthest
        centre = xyz[rows, farthest].unsqueeze(1)  # [B, 1, 3]
        min_dist = torch.minimum(min_dist, ((xyz - centre) ** 2).sum(-1))
        farthest = min_dist.argmax(-1)
    return out


@torch.no_grad()
def ball_query_torch(radius: float, nsample: int, xyz: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """Ball query: for each centre the first ``nsample`` point indices (ascending) within ``radius``.

    Balls with fewer than ``nsample`` points are padded with their first (lowest) index, as in the
    reference CUDA op. A ball that contains no point at all (only possible with centres that are not
    points of ``xyz``) falls back to the nearest point.

    Args:
        radius: ball radius.
        nsample: neighbours per centre (``<= N``).
        xyz: ``[B, N, 3]`` points.
        centers: ``[B, S, 3]`` query centres.

    Returns:
        ``[B, S, nsample]`` int64 indices.
    """
    n = xyz.shape[1]
    d2 = square_distance(centers.float(), xyz.float())  # [B, S, N]
    ar = torch.arange(n, device=xyz.device)
    idx = torch.where(d2 <= radius * radius, ar, n)
    idx = torch.topk(idx, nsample, dim=-1, largest=False, sorted=True).values  # smallest indices first
    first = idx[..., :1]
    empty = first == n
    if bool(empty.any()):
        first = torch.where(empty, d2.argmin(-1, keepdim=True), first)
    return torch.where(idx == n, first, idx)


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContactPredictorConfig:
    """Architecture of the Contact Predictor (defaults: the reference PointNet++ SSG segmentation net)."""

    npoints: tuple[int, ...] = (1024, 256, 64, 16)
    radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.8)
    nsamples: tuple[int, ...] = (32, 32, 32, 32)
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
    # FP layers in the order they are applied (coarsest first); the last one gives the per-point feature.
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256), (256, 128), (128, 128, 128))
    head_hidden: int = 128
    leaky_relu_slope: float = 0.01
    norm: str = "batch"  # "batch" | "group" | "none"

    def __post_init__(self) -> None:
        n_sa = len(self.npoints)
        if not (len(self.radii) == len(self.nsamples) == len(self.sa_mlps) == len(self.fp_mlps) == n_sa):
            raise ValueError("npoints, radii, nsamples, sa_mlps and fp_mlps must have the same length")
        if self.norm not in ("batch", "group", "none"):
            raise ValueError(f"unknown norm '{self.norm}'")

    @property
    def feature_dim(self) -> int:
        """Per-point feature size fed to the head (128 for the reference net)."""
        return int(self.fp_mlps[-1][-1])

    @classmethod
    def small(cls, **overrides) -> "ContactPredictorConfig":
        """A narrow variant for fast CPU tests (same topology: 4 SA + 4 FP layers, same radii)."""
        cfg = cls(
            npoints=(256, 64, 16, 8),
            radii=(0.1, 0.2, 0.4, 0.8),
            nsamples=(16, 16, 16, 8),
            sa_mlps=((16, 16, 32), (32, 32, 64), (64, 64, 128), (64, 64, 128)),
            fp_mlps=((128, 128), (64, 64), (64, 64), (64, 64, 64)),
            head_hidden=64,
        )
        return replace(cfg, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------------
# Layers
# --------------------------------------------------------------------------------------------------


def _norm(kind: str, channels: int, dims: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels) if dims == 2 else nn.BatchNorm1d(channels)
    if kind == "group":
        groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
        return nn.GroupNorm(groups, channels)
    return nn.Identity()


def _shared_mlp(in_ch: int, channels: Sequence[int], norm: str, dims: int) -> nn.Sequential:
    conv = nn.Conv2d if dims == 2 else nn.Conv1d
    layers: list[nn.Module] = []
    for out_ch in channels:
        layers += [conv(in_ch, out_ch, 1, bias=norm == "none"), _norm(norm, out_ch, dims), nn.ReLU(inplace=True)]
        in_ch = out_ch
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """PointNet++ single-scale-grouping set abstraction: FPS -> ball query -> shared MLP -> max-pool."""

    def __init__(self, npoint: int, radius: float, nsample: int, in_features: int, mlp: Sequence[int], norm: str):
        super().__init__()
        self.npoint, self.radius, self.nsample = int(npoint), float(radius), int(nsample)
        self.mlp = _shared_mlp(in_features + 3, mlp, norm, dims=2)
        self.out_features = int(mlp[-1])

    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None,
        fps_fn: FPSFn,
        ball_query_fn: BallQueryFn,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``xyz [B, N, 3]``, ``features [B, N, C] | None`` -> ``(new_xyz [B, S, 3], new_features [B, S, C'])``."""
        n = xyz.shape[1]
        s, k = min(self.npoint, n), min(self.nsample, n)
        centre_idx = fps_fn(xyz.detach(), s).long()
        new_xyz = index_points(xyz, centre_idx)  # [B, S, 3]
        group_idx = ball_query_fn(self.radius, k, xyz.detach(), new_xyz.detach()).long()  # [B, S, K]
        grouped = index_points(xyz, group_idx) - new_xyz.unsqueeze(2)  # [B, S, K, 3]
        if features is not None:
            grouped = torch.cat([grouped, index_points(features, group_idx)], dim=-1)
        x = self.mlp(grouped.permute(0, 3, 1, 2).contiguous())  # [B, C', S, K]
        return new_xyz, x.amax(dim=-1).transpose(1, 2).contiguous()


def three_nn_torch(query: torch.Tensor, ref: torch.Tensor, k: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d2 [B, N, k], idx [B, N, k])``: the ``k`` nearest ``ref [B, S, 3]`` points of every
    ``query [B, N, 3]`` point, ascending (a ``[B, N, S]`` distance matrix and ``topk``)."""
    d2 = square_distance(query, ref)
    return torch.topk(d2, k, dim=-1, largest=False)


KNNFn = Callable[[torch.Tensor, torch.Tensor, int], "tuple[torch.Tensor, torch.Tensor]"]
"""``three_nn(query [B, N, 3], ref [B, S, 3], k) -> (d2 [B, N, k], idx [B, N, k])``, ascending."""


class FeaturePropagation(nn.Module):
    """PointNet++ feature propagation: inverse-distance 3-NN interpolation + skip link + shared MLP."""

    def __init__(self, in_features: int, mlp: Sequence[int], norm: str):
        super().__init__()
        self.mlp = _shared_mlp(in_features, mlp, norm, dims=1)
        self.out_features = int(mlp[-1])

    def forward(
        self,
        xyz_fine: torch.Tensor,
        xyz_coarse: torch.Tensor,
        feat_fine: torch.Tensor | None,
        feat_coarse: torch.Tensor,
        knn_fn: KNNFn = three_nn_torch,
    ) -> torch.Tensor:
        """Interpolate ``feat_coarse [B, S, C2]`` onto ``xyz_fine [B, N, 3]`` -> ``[B, N, C']``."""
        batch, n, _ = xyz_fine.shape
        s = xyz_coarse.shape[1]
        if s == 1:
            interp = feat_coarse.expand(batch, n, feat_coarse.shape[-1])
        else:
            d2, idx = knn_fn(xyz_fine.detach(), xyz_coarse.detach(), min(3, s))  # [B, N, k] each
            w = 1.0 / (d2 + 1e-8)
            w = w / w.sum(-1, keepdim=True)
            interp = (index_points(feat_coarse, idx) * w.unsqueeze(-1)).sum(dim=2)
        x = interp if feat_fine is None else torch.cat([feat_fine, interp], dim=-1)
        return self.mlp(x.transpose(1, 2).contiguous()).transpose(1, 2).contiguous()


# --------------------------------------------------------------------------------------------------
# Contact Predictor
# --------------------------------------------------------------------------------------------------


def _warp_kernel_or(name: str, fallback, use_warp: bool):
    """``warp_afford.kernels.<name>`` when ``use_warp`` and importable, else ``fallback``."""
    if use_warp:
        try:
            import warp_afford.kernels as kernels

            return getattr(kernels, name)
        except Exception:  # noqa: BLE001 - no Warp: the torch version
            pass
    return fallback


def _load_warp_fps() -> FPSFn | None:
    try:
        from warp_afford.kernels import farthest_point_sample  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - the kernel module is optional (being written elsewhere / no Warp)
        return None
    return farthest_point_sample


class _FPSDispatch:
    """Use the Warp FPS kernel when available (and enabled), the torch FPS otherwise."""

    def __init__(self, use_warp: bool):
        self.use_warp = use_warp
        self._warp_fn: FPSFn | None = None
        self._warp_tried = False

    def __call__(self, xyz: torch.Tensor, num_samples: int) -> torch.Tensor:
        if self.use_warp and num_samples < xyz.shape[1]:
            if not self._warp_tried:
                self._warp_tried = True
                self._warp_fn = _load_warp_fps()
            if self._warp_fn is not None:
                try:
                    return self._warp_fn(xyz.contiguous().float(), num_samples).long()
                except Exception as exc:  # noqa: BLE001
                    warnings.warn(f"Warp farthest_point_sample failed ({exc!r}); falling back to torch FPS.")
                    self._warp_fn = None
        return farthest_point_sample_torch(xyz, num_samples)

    @property
    def backend(self) -> str:
        """``"warp"`` once the kernel has been loaded and works, else ``"torch"``."""
        return "warp" if self._warp_fn is not None else "torch"


class ContactPredictor(nn.Module):
    """PointNet++ SSG segmentation network producing a per-point contact (affordance) score.

    Args:
        in_features: extra per-point features besides xyz (0: xyz only).
        config: architecture; defaults to the reference net (:class:`ContactPredictorConfig`).
        fps_fn: farthest point sampling ``(xyz [B,N,3], S) -> [B,S]``; default: the Warp kernel if
            ``use_warp_kernels`` and importable, else :func:`farthest_point_sample_torch`.
        ball_query_fn: ``(radius, nsample, xyz [B,N,3], centres [B,S,3]) -> [B,S,nsample]``; default
            the Warp kernel ``warp_afford.kernels.ball_query`` if ``use_warp_kernels``, else
            :func:`ball_query_torch`.
        three_nn_fn: ``(query [B,N,3], ref [B,S,3], k) -> (d2, idx [B,N,k])`` of the feature
            propagation; default the Warp kernel ``warp_afford.kernels.three_nn`` if
            ``use_warp_kernels``, else :func:`three_nn_torch`.
        use_warp_kernels: use the project's Warp kernels (FPS lazily, ball query, three-NN).

    Shapes: ``forward(xyz [B,N,3], features [B,N,C] | None) -> scores [B,N]`` in (0, 1);
    ``logits(...)`` returns the pre-sigmoid values; ``point_features(...)`` the 128-d per-point feature.
    """

    def __init__(
        self,
        in_features: int = 0,
        config: ContactPredictorConfig | None = None,
        fps_fn: FPSFn | None = None,
        ball_query_fn: BallQueryFn | None = None,
        use_warp_kernels: bool = True,
        three_nn_fn: KNNFn | None = None,
    ) -> None:
        super().__init__()
        self.config = config if config is not None else ContactPredictorConfig()
        self.in_features = int(in_features)
        cfg = self.config
        self.fps_fn: FPSFn = fps_fn if fps_fn is not None else _FPSDispatch(use_warp_kernels)
        # Warp kernels with the same semantics as the torch versions (no [B, S, N] / [B, N, S] tensors).
        self.ball_query_fn: BallQueryFn = ball_query_fn or _warp_kernel_or("ball_query", ball_query_torch, use_warp_kernels)
        self.three_nn_fn: KNNFn = three_nn_fn or _warp_kernel_or("three_nn", three_nn_torch, use_warp_kernels)

        self.sa = nn.ModuleList()
        level_feats = [self.in_features]
        c = self.in_features
        for npoint, radius, nsample, mlp in zip(cfg.npoints, cfg.radii, cfg.nsamples, cfg.sa_mlps):
            layer = SetAbstraction(npoint, radius, nsample, c, mlp, cfg.norm)
            self.sa.append(layer)
            c = layer.out_features
            level_feats.append(c)

        # FP layers, coarsest first: level L (coarse) -> level L-1 (fine, with skip features).
        self.fp = nn.ModuleList()
        coarse = level_feats[-1]
        for i, mlp in enumerate(cfg.fp_mlps):
            skip = level_feats[len(level_feats) - 2 - i]
            layer = FeaturePropagation(skip + coarse, mlp, cfg.norm)
            self.fp.append(layer)
            coarse = layer.out_features

        self.head = nn.Sequential(
            nn.Linear(cfg.feature_dim, cfg.head_hidden),
            nn.LeakyReLU(cfg.leaky_relu_slope),
            nn.Linear(cfg.head_hidden, 1),
        )

    @classmethod
    def small(cls, in_features: int = 0, **kwargs) -> "ContactPredictor":
        """Narrow CPU-test variant (:meth:`ContactPredictorConfig.small`)."""
        return cls(in_features=in_features, config=ContactPredictorConfig.small(), **kwargs)

    def point_features(self, xyz: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Per-point feature ``[B, N, feature_dim]`` (128-d for the reference net).

        ``xyz`` may also be ``[B, N, 3 + in_features]`` (xyz then features) when ``features`` is None.
        """
        if features is None and self.in_features and xyz.dim() == 3 and xyz.shape[-1] == 3 + self.in_features:
            xyz, features = xyz[..., :3], xyz[..., 3:]
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz must be [B, N, 3], got {tuple(xyz.shape)}")
        if self.in_features:
            if features is None or features.shape[:2] != xyz.shape[:2] or features.shape[-1] != self.in_features:
                raise ValueError(f"features must be [B, N, {self.in_features}]")
        else:
            features = None
        xyzs: list[torch.Tensor] = [xyz]
        feats: list[torch.Tensor | None] = [features]
        for sa in self.sa:
            new_xyz, new_feat = sa(xyzs[-1], feats[-1], self.fps_fn, self.ball_query_fn)
            xyzs.append(new_xyz)
            feats.append(new_feat)
        x = feats[-1]
        assert x is not None
        levels = len(self.sa)
        for i, fp in enumerate(self.fp):
            fine = levels - 1 - i
            x = fp(xyzs[fine], xyzs[fine + 1], feats[fine], x, self.three_nn_fn)
        return x

    def logits(self, xyz: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Pre-sigmoid scores ``[B, N]``."""
        return self.head(self.point_features(xyz, features)).squeeze(-1)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Affordance scores ``[B, N]`` in (0, 1)."""
        return torch.sigmoid(self.logits(xyz, features))

