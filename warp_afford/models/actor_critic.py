"""PointNet actor / critic model for rsl-rl 5.x (used unchanged, no fork).

rsl-rl 5 builds the actor and the critic as two separate "models" from the runner configuration::

    actor  = resolve_callable(cfg["actor"]["class_name"])(obs, cfg["obs_groups"], "actor", num_actions, **rest)
    critic = resolve_callable(cfg["critic"]["class_name"])(obs, cfg["obs_groups"], "critic", 1, **rest)

:class:`PointNetModel` follows rsl-rl's ``CNNModel``: every selected observation group whose tensor is 3-D
``[E, P, C]`` (a point cloud) is encoded by a :class:`~warp_afford.models.pointnet.PointNetEncoder`
(one encoder per point-cloud group) into a 128-d feature; 2-D groups ``[E, S]`` are concatenated
(optionally normalised with rsl-rl's ``EmpiricalNormalization``) and joined with the point features;
a head MLP (512-512-64, ELU) gives the output. The actor gets a distribution via ``distribution_cfg``;
:func:`default_train_cfg` uses rsl-rl's ``GaussianDistribution`` with ``std_type="log"``: the parameter is
``log std``, the distribution's standard deviation is ``exp(param)`` - not squared (a defect of the public
RLAfford code, which built the covariance scale from ``std * std``).

Sharing one PointNet between actor and critic (as in the reference): set ``share_cnn_encoders=True`` in the
``algorithm`` config. rsl-rl then passes ``cnns=actor.cnns`` to the critic. The critic keeps a reference
to these encoders *without registering them as its submodules*, so that PPO's optimiser (built over
``chain(actor.parameters(), critic.parameters())``) sees every encoder parameter exactly once (a registered
shared module would be listed twice and updated twice by Adam per step). Gradients of both losses reach the
shared encoder; it is saved (and loaded) with the actor's state dict.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import torch
import torch.nn as nn
from tensordict import TensorDict

from rsl_rl.models import MLPModel
from rsl_rl.modules import HiddenState

from .pointnet import PlainPointNetEncoder, PointNetEncoder
from .value_norm import ValueNormalizer, value_norm_mode

__all__ = ["PointNetModel", "default_train_cfg", "export_policy", "DEFAULT_POINTNET_CFG"]

DEFAULT_POINTNET_CFG: dict[str, Any] = {
    "point_dims": [256, 256],
    "max_channels": 128,
    "global_dims": [256],
    "output_dim": 128,
    "activation": "relu",
    "subtract_mean_coords": True,
}
"""Reference PointNet: per-point [C, 256, 256], max-pool 128 ch + mean-pool 128 ch, MLP 256 -> 256 -> 128."""


class PointNetModel(MLPModel):
    """PointNet + MLP model for rsl-rl 5.x (actor or critic).

    Args:
        obs: observation TensorDict (``[E, S]`` and ``[E, P, C]`` groups).
        obs_groups: observation sets -> groups (the runner's ``obs_groups``).
        obs_set: ``"actor"`` or ``"critic"``.
        output_dim: action dimension (actor) or 1 (critic).
        hidden_dims: head MLP widths (reference 512-512-64).
        activation: head activation (reference ELU).
        obs_normalization: normalise the concatenated 2-D groups with rsl-rl's EmpiricalNormalization
            (point clouds are never normalised).
        distribution_cfg: rsl-rl distribution config (actor), e.g. ``{"class_name": "GaussianDistribution", ...}``.
        pointnet_cfg: :class:`PointNetEncoder` kwargs, either one dict for all point-cloud groups or
            ``{group: dict}``; defaults to :data:`DEFAULT_POINTNET_CFG`.
        cnns: encoders to share (passed by rsl-rl when ``share_cnn_encoders`` is set); not registered here.
        value_normalization: (critic) predict normalised values through a
            :class:`~warp_afford.models.value_norm.ValueNormalizer` (``self.value_normalizer``, saved in the
            state dict): the forward pass returns denormalised values unless its ``raw`` flag is set
            (``train/run.py --value-norm``; :class:`warp_afford.ppo.AffordPPO` updates it). True or
            ``"cumulative"``: statistics only; ``"popart"``: the head rescaled at every update as well.
    """

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        hidden_dims: tuple[int, ...] | list[int] = (512, 512, 64),
        activation: str = "elu",
        obs_normalization: bool = False,
        distribution_cfg: dict | None = None,
        pointnet_cfg: dict[str, Any] | None = None,
        cnns: nn.ModuleDict | dict[str, nn.Module] | None = None,
        value_normalization: bool | str = False,
    ) -> None:
        # Split the active groups into 1-D and point-cloud groups (sets self.obs_groups_pc & co.).
        self._get_obs_dim(obs, obs_groups, obs_set)

        shared = cnns is not None
        if shared:
            if set(cnns.keys()) != set(self.obs_groups_pc):
                raise ValueError("Models sharing PointNet encoders must use the same point-cloud observation groups.")
            for g, c in zip(self.obs_groups_pc, self.obs_channels_pc):
                if getattr(cnns[g], "in_channels", c) != c:
                    raise ValueError(f"Shared encoder for '{g}' expects {cnns[g].in_channels} channels, got {c}.")
            encoders = cnns if isinstance(cnns, nn.ModuleDict) else nn.ModuleDict(cnns)
        else:
            cfg = copy.deepcopy(pointnet_cfg) if pointnet_cfg is not None else copy.deepcopy(DEFAULT_POINTNET_CFG)
            per_group = bool(cfg) and all(isinstance(v, dict) for v in cfg.values())
            if per_group and set(cfg.keys()) != set(self.obs_groups_pc):
                raise ValueError("Per-group pointnet_cfg must have one entry per point-cloud observation group.")
            encoders = nn.ModuleDict(
                {
                    g: PointNetEncoder(c, **(cfg[g] if per_group else cfg))
                    for g, c in zip(self.obs_groups_pc, self.obs_channels_pc)
                }
            )
        self.pc_latent_dim = sum(int(encoders[g].output_dim) for g in self.obs_groups_pc)

        super().__init__(
            obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization, distribution_cfg
        )
        if not self.obs_groups and obs_normalization:
            # Nothing 1-D to normalise.
            self.obs_normalization = False
            self.obs_normalizer = nn.Identity()

        self.shares_encoders = shared
        if shared:
            for e in encoders.values():
                e.reuse_last = True  # actor then critic on the same observations: encode once
            # A plain list keeps the modules out of self._modules (see module docstring).
            self._shared_encoders = [encoders]
        else:
            self.encoders = encoders
        mode = value_norm_mode(value_normalization)
        if mode and distribution_cfg is not None:
            raise ValueError("value_normalization is for the critic (a model without a distribution)")
        self.value_normalizer = ValueNormalizer(popart=mode == "popart") if mode else None

    def forward(self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state: HiddenState = None,
                stochastic_output: bool = False) -> torch.Tensor:
        """rsl-rl's forward pass; with a value normaliser (critic), the denormalised value ``[E, 1]``
        unless ``value_normalizer.raw`` is set (then the head's normalised output)."""
        out = super().forward(obs, masks, hidden_state, stochastic_output)
        vn = self.value_normalizer
        if vn is not None and not vn.raw:
            out = vn.denormalize(out)
        return out

    # ------------------------------------------------------------------ rsl-rl hooks
    @property
    def cnns(self) -> nn.ModuleDict:
        """The point-cloud encoders (named ``cnns`` for rsl-rl's ``share_cnn_encoders`` mechanism)."""
        if self.shares_encoders:
            return self._shared_encoders[0]
        return self.encoders

    def get_latent(
        self, obs: TensorDict, masks: torch.Tensor | None = None, hidden_state: HiddenState = None
    ) -> torch.Tensor:
        """``[E, S_total + 128 * num_point_groups]``: normalised 1-D groups then point-cloud features."""
        encoders = self.cnns
        latent_pc = torch.cat([encoders[g](obs[g]) for g in self.obs_groups_pc], dim=-1)
        if not self.obs_groups:
            return latent_pc
        return torch.cat([super().get_latent(obs), latent_pc], dim=-1)

    def update_normalization(self, obs: TensorDict) -> None:
        if self.obs_groups:
            super().update_normalization(obs)

    def _get_obs_dim(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str) -> tuple[list[str], int]:
        groups_1d: list[str] = []
        dim_1d = 0
        groups_pc: list[str] = []
        points_pc: list[int] = []
        channels_pc: list[int] = []
        for g in obs_groups[obs_set]:
            shape = obs[g].shape
            if len(shape) == 3:  # E, P, C
                groups_pc.append(g)
                points_pc.append(int(shape[1]))
                channels_pc.append(int(shape[2]))
            elif len(shape) == 2:  # E, S
                groups_1d.append(g)
                dim_1d += int(shape[-1])
            else:
                raise ValueError(f"Invalid observation shape for '{g}': {tuple(shape)} (expected [E, S] or [E, P, C])")
        if not groups_pc:
            raise ValueError("No point-cloud ([E, P, C]) observation group; use rsl-rl's MLPModel instead.")
        self.obs_groups_pc = groups_pc
        self.obs_points_pc = points_pc
        self.obs_channels_pc = channels_pc
        return groups_1d, dim_1d

    def _get_latent_dim(self) -> int:
        return self.obs_dim + self.pc_latent_dim

    # ------------------------------------------------------------------ export
    def export_inputs(self, obs: TensorDict) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Split observations into the exported modules' inputs: ``(obs_1d [E, S], [points [E, P, C], ...])``."""
        if self.obs_groups:
            obs_1d = torch.cat([obs[g] for g in self.obs_groups], dim=-1)
        else:
            obs_1d = obs[self.obs_groups_pc[0]].new_zeros(obs.batch_size[0], 0)
        return obs_1d, [obs[g] for g in self.obs_groups_pc]

    def as_jit(self) -> nn.Module:
        """TorchScript-friendly deterministic copy: ``forward(obs_1d, [points...]) -> actions``."""
        return _TorchPointNetModel(self)

    def as_onnx(self, verbose: bool = False) -> nn.Module:
        """ONNX-friendly deterministic copy: ``forward(obs_1d, *points) -> actions``."""
        return _OnnxPointNetModel(self, verbose)


class _ExportBase(nn.Module):
    def __init__(self, model: PointNetModel) -> None:
        super().__init__()
        self.has_1d = bool(model.obs_groups)
        self.obs_normalizer = copy.deepcopy(model.obs_normalizer)
        self.encoders = nn.ModuleList([PlainPointNetEncoder(copy.deepcopy(model.cnns[g])) for g in model.obs_groups_pc])
        self.mlp = copy.deepcopy(model.mlp)
        if model.distribution is not None:
            self.deterministic_output = model.distribution.as_deterministic_output_module()
        else:
            self.deterministic_output = nn.Identity()

    def _run(self, obs_1d: torch.Tensor, points: list[torch.Tensor]) -> torch.Tensor:
        feats: list[torch.Tensor] = []
        if self.has_1d:
            feats.append(self.obs_normalizer(obs_1d))
        for i, enc in enumerate(self.encoders):
            feats.append(enc(points[i]))
        return self.deterministic_output(self.mlp(torch.cat(feats, dim=-1)))


class _TorchPointNetModel(_ExportBase):
    def forward(self, obs_1d: torch.Tensor, points: list[torch.Tensor]) -> torch.Tensor:
        return self._run(obs_1d, points)

    @torch.jit.export
    def reset(self) -> None:
        pass


class _OnnxPointNetModel(_ExportBase):
    is_recurrent: bool = False

    def __init__(self, model: PointNetModel, verbose: bool = False) -> None:
        super().__init__(model)
        self.verbose = verbose
        self.obs_dim_1d = model.obs_dim
        self.groups_pc = list(model.obs_groups_pc)
        self.points_pc = list(model.obs_points_pc)
        self.channels_pc = list(model.obs_channels_pc)

    def forward(self, obs_1d: torch.Tensor, *points: torch.Tensor) -> torch.Tensor:
        return self._run(obs_1d, list(points))

    def get_dummy_inputs(self) -> tuple[torch.Tensor, ...]:
        pcs = [torch.zeros(1, p, c) for p, c in zip(self.points_pc, self.channels_pc)]
        return (torch.zeros(1, self.obs_dim_1d), *pcs)

    @property
    def input_names(self) -> list[str]:
        return ["obs", *self.groups_pc]

    @property
    def output_names(self) -> list[str]:
        return ["actions"]


def export_policy(model: PointNetModel, path: str, example_obs: TensorDict, format: str = "jit") -> str:
    """Export the deterministic policy (mean action).

    Args:
        model: a :class:`PointNetModel` (e.g. ``runner.alg.get_policy()``).
        path: output file.
        example_obs: observations used to check the export (jit) or to trace it (onnx).
        format: ``"jit"`` (TorchScript, ``torch.jit.script``; call as ``m(obs_1d, [points, ...])``) or
            ``"onnx"`` (opset 18; inputs ``obs``, one per point-cloud group; any batch size).

    Returns:
        ``path``. Inputs for a call: ``model.export_inputs(obs)``.
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    obs_1d, points = model.export_inputs(example_obs)
    obs_1d, points = obs_1d.detach().cpu(), [p.detach().cpu() for p in points]
    if format == "jit":
        module = model.as_jit().cpu().eval()
        scripted = torch.jit.script(module)
        with torch.no_grad():
            ref = module(obs_1d, points)
            out = scripted(obs_1d, points)
        if not torch.allclose(ref, out, atol=1e-5, rtol=1e-5):
            raise RuntimeError("TorchScript export does not reproduce the model output")
        scripted.save(path)
    elif format == "onnx":
        module = model.as_onnx().cpu().eval()
        # Traced at a batch of at least 2: torch.export (before 2.13) specialises a size-1 dimension
        # and would fix the batch axis at 1 despite the dynamic shape.
        if obs_1d.shape[0] < 2:
            obs_1d, points = obs_1d.repeat(2, 1), [p.repeat(2, *([1] * (p.dim() - 1))) for p in points]
        batch = torch.export.Dim("batch")
        kwargs = dict(export_params=True, opset_version=18, input_names=module.input_names,
                      output_names=module.output_names)
        try:
            torch.onnx.export(module, (obs_1d, *points), path, dynamo=True,
                              external_data=False,  # one file: the weights inside, not in a .data file beside it
                              dynamic_shapes=({0: batch}, tuple({0: batch} for _ in points)), **kwargs)
        except TypeError:  # a torch without the dynamo exporter's arguments: the TorchScript-based exporter
            torch.onnx.export(module, (obs_1d, *points), path,
                              dynamic_axes={n: {0: "batch"} for n in (*module.input_names, *module.output_names)},
                              **kwargs)
        try:  # check the file against the model where the onnx package has its reference evaluator
            from onnx.reference import ReferenceEvaluator
        except ImportError:
            ReferenceEvaluator = None
        if ReferenceEvaluator is not None:
            evaluator = ReferenceEvaluator(path)
            for n in (obs_1d.shape[0], obs_1d.shape[0] + 1):  # the traced batch and another: the axis is dynamic
                idx = torch.arange(n) % obs_1d.shape[0]
                args = (obs_1d[idx], *(p[idx] for p in points))
                out = torch.from_numpy(evaluator.run(None, dict(zip(module.input_names, (a.numpy() for a in args))))[0])
                with torch.no_grad():
                    ref = module(*args)
                if out.shape != ref.shape or not torch.allclose(ref, out, atol=1e-4, rtol=1e-4):
                    raise RuntimeError(f"ONNX export does not reproduce the model output at batch {n}")
    else:
        raise ValueError(f"unknown export format '{format}'")
    return path


def default_train_cfg(
    num_steps_per_env: int = 16,
    num_learning_epochs: int = 2,
    num_mini_batches: int = 8,
    learning_rate: float = 3e-4,
    desired_kl: float = 0.008,
    entropy_coef: float = 0.0,
    init_noise_std: float = 1.0,
    obs_groups: dict[str, list[str]] | None = None,
    share_encoder: bool = True,
    obs_normalization: bool = False,
    pointnet_cfg: dict[str, Any] | None = None,
    hidden_dims: tuple[int, ...] | list[int] = (512, 512, 64),
    save_interval: int = 50,
    logger: str = "tensorboard",
) -> dict:
    """rsl-rl 5.5 ``OnPolicyRunner`` config with the reference PPO settings.

    16 steps per env and iteration, 2 epochs, 8 minibatches, clip 0.2, gamma 0.99, lambda 0.95, value
    coefficient 2.0, lr 3e-4 with the adaptive KL schedule (desired KL 0.008), max grad norm 1, entropy
    coefficient 0 (the reference sets none; exploration comes from the learned std, init 1.0).
    ``obs_groups`` defaults to ``{"actor": ["policy", "points"], "critic": ["policy", "points"]}``.
    """
    groups = obs_groups if obs_groups is not None else {"actor": ["policy", "points"], "critic": ["policy", "points"]}
    pn = copy.deepcopy(pointnet_cfg) if pointnet_cfg is not None else copy.deepcopy(DEFAULT_POINTNET_CFG)
    model_cls = f"{PointNetModel.__module__}:{PointNetModel.__qualname__}"
    return {
        "num_steps_per_env": int(num_steps_per_env),
        "save_interval": int(save_interval),
        "check_for_nan": True,
        "logger": logger,
        "obs_groups": copy.deepcopy(groups),
        "algorithm": {
            "class_name": "warp_afford.ppo:AffordPPO",  # rsl-rl PPO; broken envs' transitions never train
            "num_learning_epochs": int(num_learning_epochs),
            "num_mini_batches": int(num_mini_batches),
            "clip_param": 0.2,
            "gamma": 0.99,
            "lam": 0.95,
            "value_loss_coef": 2.0,
            "entropy_coef": float(entropy_coef),
            "learning_rate": float(learning_rate),
            "max_grad_norm": 1.0,
            "optimizer": "adam",
            "use_clipped_value_loss": True,
            "schedule": "adaptive",
            "desired_kl": float(desired_kl),
            "normalize_advantage_per_mini_batch": False,
            "share_cnn_encoders": bool(share_encoder),
        },
        "actor": {
            "class_name": model_cls,
            "hidden_dims": list(hidden_dims),
            "activation": "elu",
            "obs_normalization": bool(obs_normalization),
            "pointnet_cfg": copy.deepcopy(pn),
            "distribution_cfg": {
                "class_name": "rsl_rl.modules.distribution:GaussianDistribution",
                "init_std": float(init_noise_std),
                "std_type": "log",
            },
        },
        "critic": {
            "class_name": model_cls,
            "hidden_dims": list(hidden_dims),
            "activation": "elu",
            "obs_normalization": bool(obs_normalization),
            "pointnet_cfg": copy.deepcopy(pn),
        },
    }
