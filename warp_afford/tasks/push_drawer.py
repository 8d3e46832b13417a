"""Push drawer: start 0.2 m open, push it to within 0.01 m of closed (RLAfford; close tasks are
penalised by 10 x the joint position, drawers included: the x2 of drawers is for progress only).
A drawer that travels less than 0.2 m starts fully open (``Task.start_q`` clamps to the limits):
3 of the 44 shipped train drawers and 4 of the 16 test ones."""

from .base import Task

TASK = Task(name="push_drawer", category="drawer", joint_type="prismatic", mode="close", episode_length=192,
            start_open=0.2, success_threshold=0.01, progress_weight=10.0, mpr_weight=0.01)
