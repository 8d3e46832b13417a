"""Benchmark: the CP update overlapped with the PPO update (``--overlap-cp-update``) against one after the other.

    python train/bench_overlap.py --task open_door --num-envs 352 --rounds 5 --out bench_overlap.json

An ``ours`` iteration runs the PPO update and then the Contact Predictor update; they share no data, so
``--overlap-cp-update`` trains the CP in a second thread on its own CUDA stream while PPO updates the
policy. This script builds the env, loop and runner that ``train/run.py`` builds (reference settings: 6 CP
rounds for doors, 2 for drawers, over the objects in batches of 22), opens the CP's success gate and gives
every object weight, and then, per round, after a fresh rollout each (not timed):

- ``ppo_ms``: ``alg.update()`` alone;
- ``cp_ms``: the CP update alone (``loop.update``: DGT, training, batch-norm recalibration, the new scores);
- ``sequential_ms``: ``begin_update`` + PPO update + ``finish_update`` as the runner runs them by default;
- ``overlapped_ms``: the same with ``loop.cfg.overlap_update`` on.
``cp_updates`` counts the CP updates that trained (warm-up included): each of the three CP modes trains
every time, so it is 3 x (rounds + 1).

Each is wall-clock from a synchronised start to a synchronised end. Reported: the medians over the
rounds, ``overlap_speedup`` = sequential / overlapped, and ``hidden_share`` = (sequential - overlapped) /
min(ppo, cp), the share of the shorter update that the overlap hid (1: all of it). On one process per
card the CP can use what the PPO update leaves idle; under MPS with other processes there is less room,
so measure both. The CPU runs it with small sizes for a smoke test only (``--device cpu``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="open_door")
    p.add_argument("--device", default=None, help="default: cuda if available")
    p.add_argument("--num-envs", type=int, default=None, help="default 352 on a GPU, 4 on the CPU")
    p.add_argument("--num-objects", type=int, default=None, help="train objects (default: all on a GPU, 2 on the CPU)")
    p.add_argument("--rounds", type=int, default=5, help="timed rounds of each mode (after one warm-up round)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON file for the results")
    return p


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    if args.rounds < 1:
        raise SystemExit(f"--rounds {args.rounds}: give at least 1")
    import torch
    import warp as wp

    import run
    from warp_afford.runner import AffordRunner

    wp.config.quiet = True
    device = args.device or ("cuda:0" if torch.cuda.is_available() else "cpu")
    cpu = not device.startswith("cuda")
    num_envs = args.num_envs or (4 if cpu else 352)
    flags = ["--task", args.task, "--variant", "ours", "--device", device, "--num-envs", str(num_envs),
             "--seed", str(args.seed), "--no-progress"]
    num_objects = args.num_objects or (2 if cpu else None)
    if num_objects:
        flags += ["--num-objects", str(num_objects)]
    if cpu:
        flags += ["--num-points", "128"]
    rargs = run.build_parser().parse_args(flags)
    env, loop, cfg, info = run.build(rargs)
    if loop.trainer is None:
        raise SystemExit("bench_overlap: the loop has no Contact Predictor (variant ours expected)")
    loop.trainer.success_gate = -1.0  # the gate open and every object weighted: the update trains every time
    steps = cfg["num_steps_per_env"]
    runner = AffordRunner(env, cfg, loop=loop, log_dir=None, device=device, progress=False)
    alg = runner.alg

    def sync():
        if not cpu:
            torch.cuda.synchronize(device)

    def rollout():
        alg.storage.clear()  # the CP-only mode leaves the last rollout unused
        obs = env.get_observations()
        with torch.inference_mode():
            for _ in range(steps):
                obs, rew, dones, extras = env.step(alg.act(obs))
                alg.process_env_step(obs, rew, dones, extras)
            alg.compute_returns(obs)
        loop.success_rate.fill_(0.5)
        loop._ep_count.zero_()  # the EMA keeps 0.5: every object trains with the same weight each round

    def timed(fn):
        rollout()
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        return (time.perf_counter() - t0) * 1e3

    def paired(overlap):
        def fn():
            loop.cfg.overlap_update = overlap
            loop.begin_update(0)
            alg.update()
            loop.finish_update()
        return fn

    def cp_alone():
        loop.cfg.overlap_update = False  # the previous round's overlapped mode left it on
        loop.update(0)

    modes = {"ppo_ms": alg.update, "cp_ms": cp_alone, "sequential_ms": paired(False), "overlapped_ms": paired(True)}
    for name, fn in modes.items():  # warm-up: compiles, captures, module loads, allocator pools
        timed(fn)
        print(f"[bench_overlap] warm-up {name} done", flush=True)
    times = {name: [] for name in modes}
    for r in range(args.rounds):  # interleaved, so drift of the card's clock or load hits every mode alike
        for name, fn in modes.items():
            times[name].append(timed(fn))
        print(f"[bench_overlap] round {r + 1}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in times.items()), flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    shorter = min(med["ppo_ms"], med["cp_ms"])
    out = dict(task=args.task, device=device, card=torch.cuda.get_device_name(device) if not cpu else "cpu",
               num_envs=num_envs, num_objects=loop.num_objects, cp_rounds=loop.trainer.rounds,
               rounds=args.rounds, cp_updates=loop.num_cp_updates, **med, all_ms=times,
               overlap_speedup=med["sequential_ms"] / max(med["overlapped_ms"], 1e-9),
               hidden_share=(med["sequential_ms"] - med["overlapped_ms"]) / max(shorter, 1e-9))
    print(json.dumps({k: v for k, v in out.items() if k != "all_ms"}, indent=1))
    if args.out:
        d = os.path.dirname(os.path.abspath(args.out))
        os.makedirs(d, exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
