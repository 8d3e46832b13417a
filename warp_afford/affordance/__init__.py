"""Visual affordance module: Contact Predictor (CP) and its trainer."""

from .predictor import (
    ContactPredictor,
    ContactPredictorConfig,
    ball_query_torch,
    farthest_point_sample_torch,
)
from .trainer import ContactPredictorTrainer, affordance_concentration, mpo_handle_distance, weighted_dgt_loss

__all__ = [
    "ContactPredictor",
    "ContactPredictorConfig",
    "ContactPredictorTrainer",
    "affordance_concentration",
    "ball_query_torch",
    "farthest_point_sample_torch",
    "mpo_handle_distance",
    "weighted_dgt_loss",
]
