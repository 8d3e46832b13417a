"""Close door: start 0.3 rad open, push it to within 0.01 rad of closed (RLAfford)."""

from .base import Task

TASK = Task(name="close_door", category="door", joint_type="revolute", mode="close", episode_length=192,
            start_open=0.3, success_threshold=0.01, progress_weight=10.0, mpr_weight=0.1)
