"""Open door: pull a closed door open by >= 0.09 rad (RLAfford)."""

from .base import Task

TASK = Task(name="open_door", category="door", joint_type="revolute", mode="open", episode_length=192,
            start_open=0.0, success_threshold=0.09, progress_weight=10.0, mpr_weight=0.01)
