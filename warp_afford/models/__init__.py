"""Policy models for rsl-rl: PointNet encoder and the PointNet actor / critic model."""

from .actor_critic import DEFAULT_POINTNET_CFG, PointNetModel, default_train_cfg, export_policy
from .pointnet import PointNetEncoder

__all__ = ["DEFAULT_POINTNET_CFG", "PointNetEncoder", "PointNetModel", "default_train_cfg", "export_policy"]
