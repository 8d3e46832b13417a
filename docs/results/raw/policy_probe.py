"""A checkpoint's policy in a small CPU env, for the sessions' probe scripts (mu_dims.py, reward_terms.py)."""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "train"))


def policy_on_train_objects(path, n_obj=8, reps=2):
    """``(info, env, runner, policy, obs)``: the run's policy on its first ``n_obj`` train objects x ``reps``
    envs on the CPU, as eval.py builds it (the run's clouds and --set), after a reset seeded with 0."""
    import torch

    import eval as E
    from warp_afford.tasks import get_task

    ck, info = E.load_checkpoint(path, "cpu")
    objs = E.split_objects(info, get_task(info["task"]).category, "train", path)[:n_obj]
    env, runner, _ = E.policy_env(ck, info, objs, reps, "cpu", info.get("cloud_mode", "presampled"))
    policy = runner.get_inference_policy("cpu")
    torch.manual_seed(0)
    env.reset()
    return info, env, runner, policy, env.get_observations()
