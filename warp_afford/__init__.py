"""warp-afford: GPU-native end-to-end affordance learning (RLAfford) on Warp, Newton and MuJoCo Warp."""

from __future__ import annotations

__version__ = "0.1.0"

# Running from a source checkout without `pip install` (PYTHONPATH=<repo>): `warp_afford.kernels`
# lives in the top-level `kernels/` folder, mapped by the package build; make it importable too.
import os as _os

_repo = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if not _os.path.isdir(_os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "kernels")) and _os.path.isfile(
    _os.path.join(_repo, "kernels", "__init__.py")
):
    __path__.append(_repo)  # noqa: F821 - package __path__
del _os, _repo


def resolve_device(device: str | None) -> str:
    """'cuda' / 'cuda:N' / 'cpu' checked against this machine; None picks cuda:0 when present."""
    import torch
    import warp as wp

    if device is None:
        return "cuda:0" if wp.is_cuda_available() and torch.cuda.is_available() else "cpu"
    device = str(device)
    if device.startswith("cuda"):
        if not (wp.is_cuda_available() and torch.cuda.is_available()):
            from .cli import NoGPUError

            raise NoGPUError(
                f"device={device!r} was asked for, but this machine has no CUDA GPU visible to Warp and torch; "
                "use device='cpu' (commands: --device cpu; small env counts) or run on a GPU machine"
            )
        if device == "cuda":
            device = "cuda:0"
        idx = device.partition(":")[2]
        if not idx.isdigit():
            raise ValueError(f"Unknown device {device!r}; use 'cpu', 'cuda' or 'cuda:N'")
        count = min(wp.get_cuda_device_count(), torch.cuda.device_count())
        if int(idx) >= count:
            raise ValueError(f"device={device!r}: this machine has {count} CUDA GPU(s) (cuda:0 to cuda:{count - 1})")
        return device
    if device != "cpu":
        raise ValueError(f"Unknown device {device!r}; use 'cpu', 'cuda' or 'cuda:N'")
    return device


def make_env(task: str, num_envs: int, *, device: str | None = None, seed: int = 0, objects=None, split: str = "train",
             **overrides):
    """Build an rsl-rl VecEnv for ``task`` with ``num_envs`` = k objects x n replicas.

    Args:
        task: 'close_door', 'open_door', 'push_drawer' or 'pull_drawer'.
        num_envs: a multiple of the number of objects.
        device: 'cuda[:N]' or 'cpu'; None picks the GPU when there is one.
        seed: seeds reset noise, clouds and everything random in the env.
        objects: None (the shipped set of the task's category, ``split``), a directory or list of
            USD files / PartNet-Mobility folders, or a list of ``ArticulatedObject``.
        split: 'train' or 'test' (shipped set only).
        **overrides: task fields (e.g. ``success_fraction=0.75``, ``episode_length=96``) and env
            fields (``full_obs=True``, ``scene__nconmax=64``, ``robot__slider_base=False``,
            ``cloud__mode='raycast'``).
    """
    import dataclasses

    from .assets import load_objects
    from .clouds import CloudCfg
    from .env import AffordEnv, EnvCfg, apply_overrides
    from .tasks import Task, get_task

    task_fields = {f.name for f in dataclasses.fields(Task)}
    task_over = {k: v for k, v in overrides.items() if k in task_fields}
    env_over = {k: v for k, v in overrides.items() if k not in task_fields}
    t = get_task(task, **task_over)
    device = resolve_device(device)
    if objects is None:
        from .assets import shipped_split

        objs = shipped_split(t.category, split)
    else:
        # The task's category picks which joints of a PartNet-Mobility asset become objects and which
        # objects a directory search keeps; an object named explicitly of another category is an error.
        objs = load_objects(objects, category=t.category)
    for o in objs:
        want = t.joint_type
        if o.joint_type != want:
            raise ValueError(
                f"Object {o.name!r} has a {o.joint_type} joint but task {task!r} needs a {want} joint "
                f"(a {t.category}): pass {t.category} objects"
            )
    cfg = EnvCfg()
    cfg.cloud = CloudCfg(seed=seed)
    env_fields = {f.name for f in dataclasses.fields(EnvCfg)} | {"robot"}  # robot__x: scene.robot's field x
    for key in env_over:
        if key.split("__")[0] not in env_fields:
            import difflib

            close = difflib.get_close_matches(key, sorted(task_fields | env_fields), n=1)
            raise ValueError(f"Unknown option {key!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
                             + f"; task options: {sorted(task_fields)}; env options: {sorted(env_fields)} "
                             "(nested ones as cloud__mode, scene__nconmax, robot__slider_base)")
    cfg = apply_overrides(cfg, env_over)
    return AffordEnv(t, objs, num_envs, device, seed=seed, cfg=cfg)


__all__ = ["make_env", "resolve_device"]
