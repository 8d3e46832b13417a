"""Session 39 (CPU): per action dim: the deterministic policy's mean action over one episode on the first N train objects,
and the success of mean vs sampled actions on the same episodes (same resets).
Run from the repository root: python docs/results/raw/session39/mu_dims/mu_dims.py RUN/latest.pt ... (8 train objects x 2 envs,
one episode each, seeded resets; the runs of session 39 at 10 minutes, unpacked from ~/warp-afford-gpu/runs_bl10/)."""
import os, sys, torch, numpy as np
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from policy_probe import policy_on_train_objects

def run(path, n_obj=8, reps=2, steps=192, sample=False):
    _, env, runner, pol, obs = policy_on_train_objects(path, n_obj, reps)
    mus, succ = [], torch.zeros(env.num_envs, dtype=torch.bool)
    with torch.inference_mode():
        for t in range(steps):
            mu = pol(obs)
            a = runner.alg.actor(obs, stochastic_output=True) if sample else mu
            mus.append(mu.clone())
            obs, _, dones, ex = env.step(a)
            succ |= ex["success"]
            if dones.any(): break
    mu = torch.stack(mus)  # [T, E, A]
    return mu, succ

for p in sys.argv[1:]:
    for sample in (False, True):
        mu, succ = run(p, sample=sample)
        m = mu.reshape(-1, mu.shape[-1])
        print(p.split('/')[-2], "sample" if sample else "mean  ", "success", f"{succ.float().mean():.2f}",
              "mean mu per dim", " ".join(f"{x:+.2f}" for x in m.mean(0).tolist()), "| |mu|>1", " ".join(f"{x:.2f}" for x in (m.abs() > 1).float().mean(0).tolist()), flush=True)
