"""Pull drawer: pull a closed drawer open by >= 0.09 m (RLAfford; progress counts double)."""

from .base import Task

TASK = Task(name="pull_drawer", category="drawer", joint_type="prismatic", mode="open", episode_length=192,
            start_open=0.0, success_threshold=0.09, progress_weight=20.0, mpr_weight=0.01)
