"""How several training processes share one GPU on the PPO update: time slices vs MPS (torch only).

The learning evidence runs ten trainings (5 seeds x ours / rl) at 352 envs side by side on one card.
Their PPO update (78-84 % of an iteration) is many small kernels, so the question is how much of
the card each process gets: by default the contexts of different processes take time slices of the
card one after another; under an MPS daemon their kernels run side by side. This script answers it
without the simulator: every worker process runs the policy's update step alone, the shared
PointNet encoder (bf16, ``torch.compile`` as in training) with the actor and critic heads, Adam,
gradient clipping and the per-mini-batch host read of the loss that rsl-rl's PPO makes, on one
fixed random mini-batch ``[B, P, 6]``. All workers compile, meet at a start line, then count their
update steps for ``--seconds``.

    python train/bench_share_torch.py --procs 1,10 --modes time_sliced,mps --out share_torch.json

Per (mode, procs) it reports every worker's steps per second and the total of samples per second
over all workers (``total_samples_per_s``: mini-batch rows a second on the whole card). The MPS
mode starts an MPS control daemon (a user process, in a temporary pipe directory) and quits it
after its rows. Needs only torch (and Triton for the compile); ``--device cpu`` runs a float32
smoke test without the compile (time slices only: MPS is a CUDA feature).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import torch


def _worker(args) -> None:
    """One process: compile, wait for the start line, count update steps for ``args.seconds``."""
    from bench_compile_sizes import _bare_models_package

    _bare_models_package()
    from torch import nn

    from warp_afford.models.pointnet import PointNetEncoder

    dev = torch.device(args.device)
    cuda = dev.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    torch.manual_seed(args.rank)
    enc = PointNetEncoder(6, precision="bf16" if cuda else "fp32", compile=cuda).to(dev)

    def head(out: int) -> nn.Module:
        return nn.Sequential(nn.Linear(enc.output_dim + args.state_dim, 512), nn.ELU(), nn.Linear(512, 512), nn.ELU(),
                             nn.Linear(512, 64), nn.ELU(), nn.Linear(64, out)).to(dev)

    actor, critic = head(args.action_dim), head(1)
    params = [*enc.parameters(), *actor.parameters(), *critic.parameters()]
    opt = torch.optim.Adam(params, lr=3e-4)
    points = torch.randn(args.batch, args.points, 6, device=dev)  # [B, P, 6]: xyz, mask, affordance, finger
    state = torch.randn(args.batch, args.state_dim, device=dev)  # [B, S]: robot state + MPO

    def step() -> float:
        latent = torch.cat([enc(points), state], dim=-1)  # the shared encoder runs once (as in training)
        loss = actor(latent).square().mean() + 2.0 * critic(latent).square().mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        return loss.item()  # rsl-rl reads its losses back every mini-batch

    for _ in range(3):  # compile and warm up
        step()
    sync()
    open(os.path.join(args.sync_dir, f"ready_{args.rank}"), "w").close()
    go = os.path.join(args.sync_dir, "go")
    deadline = time.time() + args.wait
    while not os.path.exists(go):
        if time.time() > deadline:
            raise SystemExit(f"worker {args.rank}: no start signal within {args.wait} s")
        time.sleep(0.005)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        step()
        n += 1
    sync()
    dt = time.perf_counter() - t0
    card = torch.cuda.get_device_name() if cuda else "cpu"
    print(json.dumps(dict(rank=args.rank, steps=n, seconds=round(dt, 3), steps_per_s=round(n / dt, 3), card=card)),
          flush=True)


def _mps_start(env: dict) -> None:
    exe = shutil.which("nvidia-cuda-mps-control")
    if exe is None:
        raise SystemExit("--modes mps needs nvidia-cuda-mps-control on PATH (not found); use --modes time_sliced")
    subprocess.run([exe, "-d"], env=env, check=True)


def _mps_stop(env: dict) -> None:
    subprocess.run(["nvidia-cuda-mps-control"], input="quit\n", text=True, env=env, check=False)


def _run(args, mode: str, procs: int) -> dict:
    """``procs`` workers side by side in ``mode``; their rows and the card's total. The parent never
    touches the GPU itself (a context of its own would take time slices beside the MPS server)."""
    sync_dir = tempfile.mkdtemp(prefix="share_")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(os.path.abspath(__file__)), env.get("PYTHONPATH", "")])
    if mode == "mps":
        env["CUDA_MPS_PIPE_DIRECTORY"] = os.path.join(sync_dir, "mps_pipe")
        env["CUDA_MPS_LOG_DIRECTORY"] = os.path.join(sync_dir, "mps_log")
        os.makedirs(env["CUDA_MPS_PIPE_DIRECTORY"])
        os.makedirs(env["CUDA_MPS_LOG_DIRECTORY"])
        _mps_start(env)
    try:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--sync-dir", sync_dir, "--device", args.device,
               "--batch", str(args.batch), "--points", str(args.points), "--seconds", str(args.seconds),
               "--state-dim", str(args.state_dim), "--action-dim", str(args.action_dim), "--wait", str(args.wait)]
        workers = [subprocess.Popen([*cmd, "--rank", str(r)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True) for r in range(procs)]
        deadline = time.time() + args.wait

        def ready() -> int:
            return sum(os.path.exists(os.path.join(sync_dir, f"ready_{r}")) for r in range(procs))

        while ready() < procs:
            if any(w.poll() not in (None, 0) for w in workers) or time.time() > deadline:
                break
            time.sleep(0.05)
        all_ready = ready() == procs  # False: some timed windows did not overlap (the total is not the card's)
        open(os.path.join(sync_dir, "go"), "w").close()
        rows, errors = [], []
        for w in workers:
            try:  # a worker hung in a CUDA call (a broken MPS daemon, say) must not hang the benchmark
                out, err = w.communicate(timeout=args.seconds + args.wait)
            except subprocess.TimeoutExpired:
                w.kill()
                out, err = w.communicate()
                err += f"\nkilled: no result {args.seconds + args.wait:.0f} s after the start line"
            lines = [ln for ln in out.splitlines() if ln.startswith("{")]
            if w.returncode != 0 or not lines:
                errors.append(f"rc={w.returncode}: {err.strip().splitlines()[-1] if err.strip() else 'no output'}")
            else:
                rows.append(json.loads(lines[-1]))
    finally:
        if mode == "mps":
            _mps_stop(env)
        shutil.rmtree(sync_dir, ignore_errors=True)
    return dict(mode=mode, procs=procs, ran=len(rows), started_together=all_ready, batch=args.batch, points=args.points,
                steps_per_s=[r["steps_per_s"] for r in rows],
                total_samples_per_s=round(sum(r["steps_per_s"] for r in rows) * args.batch, 3),
                errors=errors, card=rows[0]["card"] if rows else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procs", default="1,10", help="comma-separated process counts")
    ap.add_argument("--modes", default="time_sliced,mps", help="time_sliced and/or mps")
    ap.add_argument("--batch", type=int, default=704, help="mini-batch rows (352 envs x 16 steps / 8 mini-batches)")
    ap.add_argument("--points", type=int, default=2112)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--state-dim", type=int, default=32)
    ap.add_argument("--action-dim", type=int, default=9)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--wait", type=float, default=300.0, help="seconds a worker may take to compile and start")
    ap.add_argument("--out", default="")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--rank", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--sync-dir", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args)
        return
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ("time_sliced", "mps"):
            raise SystemExit(f"--modes: unknown mode {m!r} (time_sliced, mps)")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_share_torch needs a CUDA GPU (torch.cuda.is_available() is False); "
                         "--device cpu --modes time_sliced runs a smoke test")
    if args.device != "cuda" and "mps" in modes:
        raise SystemExit(f"--modes mps needs --device cuda (got --device {args.device})")
    procs = [int(p) for p in args.procs.split(",")]
    if any(p < 1 for p in procs):
        raise SystemExit(f"--procs: every count must be >= 1 (got {args.procs!r})")
    rows = []
    for m in modes:
        for p in procs:
            row = _run(args, m, p)
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
