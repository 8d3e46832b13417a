"""Shared fixtures: small CPU envs over shipped objects (module-level caches keep the suite fast)."""

from __future__ import annotations

import functools

import pytest
import torch

SMALL_CLOUD = dict(cloud__num_points=256, cloud__num_surface=1024)


@functools.lru_cache(maxsize=None)
def shipped(category: str, split: str = "train"):
    from warp_afford.assets import shipped_split

    return tuple(shipped_split(category, split))


def small_env(task: str, object_ids, replicas: int = 1, **overrides):
    """A CPU env over the given shipped objects of the task's category."""
    from warp_afford import make_env
    from warp_afford.tasks import get_task

    cat = get_task(task).category
    objs = [shipped(cat)[i] for i in object_ids]
    kw = dict(SMALL_CLOUD)
    kw.update(overrides)
    return make_env(task, len(objs) * replicas, device="cpu", seed=kw.pop("seed", 0), objects=objs, **kw)


@pytest.fixture(scope="session")
def door_env():
    """close_door over shipped doors 0 and 1, two replicas each (4 worlds)."""
    return small_env("close_door", [0, 1], replicas=2)


@pytest.fixture(scope="module")
def single_thread():
    """Tiny ops: one intra-op thread is faster and robust to a busy machine (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
