"""Session 43 (CPU): does a trained ours policy use what its trained CP shows it? Session 41's and 40's
open_door ours checkpoints evaluated with `train/eval.py --ablate map|mpo|both` (the run's untrained CP in
place of the trained one for the affordance channel, the MPO, or both; map_shuffled, the control: the
trained scores moved to random points of the same object) against the same checkpoint unablated. Every condition of one checkpoint runs the same envs and reset draws (the eval env is seeded
by the run's seed), so objects pair across conditions: p is a two-sided sign-flip test over the train
objects of the paired per-object success differences (100k random flips). Run from the repository root:
python docs/results/raw/session43/ablate/compare.py > docs/results/raw/session43/ablate/compare.txt"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # docs/results/raw
from seed_tables import print_ablations  # noqa: E402

D = os.path.dirname(os.path.abspath(__file__))
RUNS = (("session 41, handle_weight=0, ours s1 (gate open)", "r2e2_s1"),
        ("session 41, handle_weight=0, ours s3 (gate open)", "r2e2_s3"),
        ("session 40, with the handle term, 16 min, ours s0", "od16_r2e2_s0"),
        ("session 40, with the handle term, 16 min, ours s3", "od16_r2e2_s3"))
CONDITIONS = ("none", "map", "mpo", "both", "map_shuffled")

print_ablations(D, RUNS, CONDITIONS)
