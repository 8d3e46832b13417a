"""Session 47: the dense and the fast (critical + first-layer kernels) 20-iteration runs of seed 0 side by
side (pull_drawer, ours, 4092 envs, --success-gate 0, H200): every 3rd iteration of the training scalars,
and the per-stage ms of perf.json. Run from the repository root:
python docs/results/raw/session47/smoke20/compare.py > docs/results/raw/session47/smoke20/compare.txt"""
import glob
import json
import os

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

D = os.path.dirname(os.path.abspath(__file__))
RUNS = ("run20_dense", "run20_fast")
TAGS = ("Train/mean_reward", "Episode/success_rate", "Affordance/cp_loss", "Affordance/mpo_handle_distance",
        "Loss/value", "Loss/surrogate", "Loss/entropy", "Loss/kl_mean", "Policy/mean_std", "Reward/progress")
acc = {}
for r in RUNS:
    acc[r] = EventAccumulator(glob.glob(f"{D}/{r}/events*")[0])
    acc[r].Reload()
for t in TAGS:
    print(t)
    for r in RUNS:
        print(f"  {r[6:]:5s}", " ".join(f"{e.value:8.4f}" for e in acc[r].Scalars(t)[::3]))
print("ms per iteration (perf.json)")
for r in RUNS:
    p = json.load(open(f"{D}/{r}/perf.json"))
    ms = p["ms_per_iteration"]
    print(f"  {r[6:]:5s}", "  ".join(f"{k} {v:6.1f}" for k, v in ms.items()),
          f" env-steps/s {p['env_steps_per_s']:8.0f}  iterations timed {p['iterations_timed']}")
