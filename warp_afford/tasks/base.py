"""What a task declares: which objects it takes, its start state, reward and success.

A task is a small declarative object; the env calls ``start_q``, ``reward`` and ``success`` with
device tensors only (no host round trip). ``TaskView`` is the read-only slice of the env's state
the task sees, with frames in the names.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class TaskView:
    """Per-env quantities a task may read (all [E, ...] device tensors, world frame unless named)."""

    part_q: torch.Tensor
    """float32 [E]: object joint value (0 = closed) [rad or m]."""
    part_qd: torch.Tensor
    """float32 [E]: object joint velocity."""
    part_q_start: torch.Tensor
    """float32 [E]: joint value at episode start."""
    part_q_lower: torch.Tensor
    """float32 [E]: closed limit."""
    part_q_upper: torch.Tensor
    """float32 [E]: open limit."""
    hand_tip_world: torch.Tensor
    """float32 [E, 3]: grasp centre between the fingers."""
    hand_axis_world: torch.Tensor
    """float32 [E, 3]: the hand's approach axis (unit)."""
    handle_world: torch.Tensor
    """float32 [E, 3]: handle centre of the target part."""
    part_front_world: torch.Tensor
    """float32 [E, 3]: outward normal of the target part's front (unit)."""


def distance_reward(d: torch.Tensor, near: float) -> torch.Tensor:
    """RLAfford's distance shaping: (1 / (1 + d^2))^2, doubled when d <= near."""
    r = (1.0 / (1.0 + d * d)) ** 2
    return torch.where(d <= near, 2.0 * r, r)


@dataclass
class Task:
    """A cabinet task: open or close the object's single target joint."""

    name: str
    category: str
    """Object family it uses: 'door' or 'drawer'."""
    joint_type: str
    """'revolute' or 'prismatic'."""
    mode: str
    """'open' or 'close'."""
    episode_length: int = 192
    start_open: float = 0.0
    """Start joint value (close tasks start open) [rad or m], clamped to the object's range."""
    success_threshold: float = 0.09
    """open: success when q - lower >= threshold; close: when q - lower <= threshold."""
    success_fraction: float | None = None
    """If set (open tasks), success needs q - lower >= fraction * (upper - lower) instead (stricter test)."""
    progress_weight: float = 10.0
    handle_weight: float = 1.0
    """Weight of the hand-to-handle distance term (RLAfford: 1). 0 drops it (``--set handle_weight=0``):
    then only the progress term and, in the affordance variants, the MPR and MPO tell the policy where to
    hold the part (an ablation beyond the paper: the handle term already gives rl the MPR's guidance)."""
    handle_near: float = 0.12
    orientation_weight: float = 0.5
    constant: float = -0.75
    mpr_weight: float = 0.01
    """Weight of the max-affordance point reward (used by the learning code)."""

    def __post_init__(self) -> None:
        if self.success_fraction is not None and self.mode != "open":
            raise ValueError(f"success_fraction={self.success_fraction!r} applies to open tasks only; {self.name!r} "
                             "closes (its success test is q - lower <= success_threshold: set success_threshold instead)")
        if not float(self.handle_weight) >= 0.0:
            raise ValueError(f"handle_weight must be >= 0 (the hand-to-handle term's weight; 0 drops it), got {self.handle_weight!r}")
        if self.success_fraction is not None and not 0.0 < float(self.success_fraction) <= 1.0:
            raise ValueError(f"success_fraction must be in (0, 1] (a share of the joint range), got {self.success_fraction!r}")

    def start_q(self, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        return torch.clamp(lower + self.start_open, lower, upper)

    def threshold(self, v: TaskView) -> torch.Tensor:
        if self.mode == "open" and self.success_fraction is not None:
            return self.success_fraction * (v.part_q_upper - v.part_q_lower)
        return torch.full_like(v.part_q, self.success_threshold)

    def success(self, v: TaskView) -> torch.Tensor:
        """bool [E]: the success criterion at this step."""
        opening = v.part_q - v.part_q_lower
        if self.mode == "open":
            return opening >= self.threshold(v)
        return opening <= self.threshold(v)

    REWARD_TERMS = ("handle", "orientation", "progress")
    """The names of :meth:`reward_terms` (the env logs each as ``Reward/<name>``)."""

    def reward_terms(self, v: TaskView) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """float32 [E] each, weighted: the hand-to-handle distance term, the hand orientation term and
        the joint progress term of :meth:`reward` (which adds ``constant`` to their sum)."""
        d = torch.linalg.norm(v.hand_tip_world - v.handle_world, dim=-1)
        handle = self.handle_weight * distance_reward(d, self.handle_near)
        orientation = self.orientation_weight * (-(v.hand_axis_world * v.part_front_world).sum(-1))
        if self.mode == "open":
            progress = self.progress_weight * (v.part_q - v.part_q_start)
        else:
            progress = -(self.progress_weight * (v.part_q - v.part_q_lower))
        return handle, orientation, progress

    def reward(self, v: TaskView, terms: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """float32 [E]: dense task reward (RLAfford): the sum of :meth:`reward_terms` (``terms``, if
        already computed for ``v``) and ``constant``."""
        handle, orientation, progress = self.reward_terms(v) if terms is None else terms
        return handle + orientation + progress + self.constant
