"""Session 44 (CPU): does the sampled-action success of ours s7 (this session's gate-open seed that scores 0 %
with the mean action and 34 % sampled on the GPU) use what its trained CP shows it? Its 10-minute checkpoint
evaluated with `train/eval.py --actions sample` unablated, with `--ablate both` (the run's untrained CP for the
map and the MPO) and with `--ablate map_shuffled` (the trained scores moved to random points of each object).
CPU Warp, pre-sampled clouds as trained, train split, 44 objects x 4 envs x 1 episode; the conditions share the
envs, reset draws and action-noise seed. p: two-sided sign flip over the paired per-object differences, as in
session 43. Commands: `python train/eval.py --checkpoint <runs_odh59>/open_door_ours_s7/latest.pt --device cpu
--cloud-mode train --splits train --replicas 4 --episodes 1 --actions sample [--ablate both|map_shuffled]
--out docs/results/raw/session44/ablate/s7_sample_<condition>`. Run from the repository root:
python docs/results/raw/session44/ablate/compare.py > docs/results/raw/session44/ablate/compare.txt"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import print_ablations  # noqa: E402

D = os.path.dirname(os.path.abspath(__file__))
print_ablations(D, (("session 44, handle_weight=0, ours s7 (gate open 274 of 329 iterations), sampled actions",
                     "s7_sample"),), ("none", "both", "map_shuffled"))
