"""Session 41 (CPU): what each open_door policy is paid for, term by term, on one episode.
For each checkpoint: N train objects x 2 envs, one episode (192 steps, seeded resets), mean and sampled
actions; per term, the mean per env-step of the env's Reward/<term> log (weighted as the run trained:
handle_weight=0 runs get 0 for the handle term), the hand tip's distance to the handle (m, mean over
steps), the door's opening at the end (rad) and the success. Run from the repository root:
python docs/results/raw/session41/reward_terms/reward_terms.py RUN/latest.pt ...
(the runs: .gpu_keep/runs_odh for session 41, .gpu_keep/runs_od for session 40, unpacked with
train/pack_runs.py load)."""
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from policy_probe import policy_on_train_objects  # noqa: E402


def run(path, n_obj=8, reps=2, steps=192, sample=False):
    info, env, runner, pol, obs = policy_on_train_objects(path, n_obj, reps)
    logs, dist, succ = [], [], torch.zeros(env.num_envs, dtype=torch.bool)
    with torch.inference_mode():
        for _ in range(steps):
            a = runner.alg.actor(obs, stochastic_output=True) if sample else pol(obs)
            v = env._task_view()
            dist.append(torch.linalg.norm(v.hand_tip_world - v.handle_world, dim=-1).mean())
            opening = (v.part_q - v.part_q_lower).mean()
            obs, _, dones, ex = env.step(a)
            logs.append({k: float(x) for k, x in ex["log"].items() if k.startswith("Reward/")})
            succ |= ex["success"]
            if dones.any():
                break
    terms = {k: sum(d[k] for d in logs) / len(logs) for k in logs[0]}
    return info, terms, float(torch.stack(dist).mean()), float(opening), float(succ.float().mean())


for p in sys.argv[1:]:
    for sample in (False, True):
        info, terms, d, opening, s = run(p, sample=sample)
        name = p.split("/")[-2]
        hw = [x for x in info.get("set", []) if x.startswith("handle_weight")] or ["handle_weight=1"]
        print(f"{name:18s} {hw[0]:15s} {'sample' if sample else 'mean  '} success {s:.2f}  "
              + "  ".join(f"{k[7:]} {v:+.3f}" for k, v in terms.items())
              + f"  | hand-handle {d:.3f} m  opening at the end {opening:.3f} rad", flush=True)
