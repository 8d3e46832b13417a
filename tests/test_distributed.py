"""Multi-process training with torch.distributed (gloo on CPU): 2 processes, objects sharded."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import torch

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_dist_worker.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(*args, timeout=600):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_addr=127.0.0.1",
           f"--master_port={_free_port()}", WORKER, *map(str, args)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]


def test_two_processes_shard_objects_share_weights_and_resume(tmp_path):
    full = tmp_path / "full"
    torchrun(full, 2)
    r0, r1 = (torch.load(full / f"rank{i}.pt", weights_only=False) for i in (0, 1))
    assert r0["iter"] == r1["iter"] == 2
    # Objects are sharded: each rank owns different objects and their contact buffers.
    assert set(r0["objects"]).isdisjoint(r1["objects"]) and len(r0["objects"]) == 2
    # Policy and Contact Predictor stay identical across ranks (averaged gradients, BN statistics).
    for part in ("actor", "cp"):
        for k in r0[part]:
            torch.testing.assert_close(r0[part][k], r1[part][k], rtol=0, atol=0, msg=f"{part}.{k}")
    # Rank 0's checkpoint holds every rank's buffers.
    ck = torch.load(full / "model_1.pt", weights_only=False)
    assert ck["world_size"] == 2 and len(ck["ranks"]) == 2
    assert all("buffer" in r["affordance"] for r in ck["ranks"])

    # Resume from iteration 1 with the same world size: the same final weights as the full run.
    res = tmp_path / "resumed"
    torchrun(res, 1, full / "model_1.pt")
    q0 = torch.load(res / "rank0.pt", weights_only=False)
    assert q0["iter"] == 2
    for part in ("actor", "cp"):
        for k in r0[part]:
            torch.testing.assert_close(q0[part][k], r0[part][k], rtol=0, atol=0, msg=f"resume {part}.{k}")
    torch.testing.assert_close(q0["buffer"]["positions"], r0["buffer"]["positions"], rtol=0, atol=0)


def test_value_norm_statistics_are_shared_across_processes(tmp_path):
    """``--value-norm`` under two processes: both ranks hold the same normaliser (and critic), whose
    statistics count every rank's returns (all-reduced), after two iterations."""
    out = tmp_path / "vn"
    torchrun(out, 2, "-", "--value-norm")
    r0, r1 = (torch.load(out / f"rank{i}.pt", weights_only=False) for i in (0, 1))
    for k in r0["critic"]:
        torch.testing.assert_close(r0["critic"][k], r1["critic"][k], rtol=0, atol=0, msg=f"critic.{k}")
    assert float(r0["critic"]["value_normalizer.count"]) == 2 * (r0["num_samples"] + r1["num_samples"])
    assert float(r0["critic"]["value_normalizer.var"]) > 0.0


def test_sync_free_update_across_processes(tmp_path):
    """``--sync-free-update`` under two processes: every rank takes the same step from the all-reduced KL
    (no broadcast of the rate), so the ranks stay identical, and the weights match rsl-rl's update (which
    broadcasts its rate through a float32 tensor every mini-batch: equal up to that rounding)."""
    torchrun(tmp_path / "rsl", 2)
    torchrun(tmp_path / "sf", 2, "-", "--sync-free-update")
    a0 = torch.load(tmp_path / "rsl" / "rank0.pt", weights_only=False)
    b0, b1 = (torch.load(tmp_path / "sf" / f"rank{i}.pt", weights_only=False) for i in (0, 1))
    for k in b0["actor"]:
        torch.testing.assert_close(b0["actor"][k], b1["actor"][k], rtol=0, atol=0, msg=f"ranks: actor.{k}")
        torch.testing.assert_close(b0["actor"][k], a0["actor"][k], rtol=1e-4, atol=1e-6, msg=f"vs rsl-rl: actor.{k}")
