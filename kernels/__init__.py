"""GPU-native Warp kernels of warp-afford (imported as ``warp_afford.kernels``).

Every function takes torch tensors (or warp arrays) on one device and returns torch tensors on
that device, zero-copy, launching on torch's current stream; float32 throughout. The same code
runs on CPU Warp and CUDA.

- :mod:`.dgt`: dynamic ground truth (paper eq. 1), brute force.
- :mod:`.fps`: farthest point sampling (one block per cloud, ragged clouds).
- :mod:`.ball_query`: radius grouping for PointNet++ (first nsample points within a radius).
- :mod:`.three_nn`: the 3 nearest coarse points of every fine point (PointNet++ feature propagation).
- :mod:`.contact_buffer`: per-object contact buffer with uniform random eviction.
- :mod:`.pointcloud`: pre-sampled clouds moved with their parts, finger points, ray-cast clouds.
- :mod:`.contacts`: robot-object contacts from ``newton.Contacts`` (+ the authors' proxy).
- :mod:`.affordance_point`: max-affordance point and MPR reward.
- :mod:`.score_transfer`: per-object canonical scores carried onto observed (ray-cast) points, part-aware.
"""

from .affordance_point import max_affordance_point, mpr_reward
from .ball_query import ball_query
from .contact_buffer import ContactBuffer
from .contacts import (
    ROLE_BASE,
    ROLE_HAND,
    ROLE_OBJECT,
    ROLE_OTHER,
    ROLE_PART,
    extract_contacts,
    proxy_contacts,
)
from .dgt import dynamic_ground_truth
from .fps import farthest_point_sample, gather_points
from .pointcloud import (
    PartMeshes,
    backproject,
    finger_points,
    labels_from_shape_index,
    look_at_pose,
    look_at_rotation,
    pinhole_rays,
    policy_cloud,
    raycast_depth_labels,
    raycast_point_cloud,
    sample_cloud,
    transform_points,
    transform_points_by_part,
)
from .score_transfer import transfer_scores
from .three_nn import three_nn

__all__ = [
    "ROLE_BASE",
    "ROLE_HAND",
    "ROLE_OBJECT",
    "ROLE_OTHER",
    "ROLE_PART",
    "ContactBuffer",
    "PartMeshes",
    "backproject",
    "ball_query",
    "dynamic_ground_truth",
    "extract_contacts",
    "farthest_point_sample",
    "finger_points",
    "gather_points",
    "labels_from_shape_index",
    "look_at_pose",
    "look_at_rotation",
    "max_affordance_point",
    "mpr_reward",
    "pinhole_rays",
    "policy_cloud",
    "proxy_contacts",
    "raycast_depth_labels",
    "raycast_point_cloud",
    "sample_cloud",
    "three_nn",
    "transfer_scores",
    "transform_points",
    "transform_points_by_part",
]
