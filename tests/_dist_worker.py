"""Worker for test_distributed.py, run under torchrun with the gloo backend (2 CPU processes)."""

import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "train"))


def main(out_dir: str, iterations: int, resume: str | None, extra: list[str]):
    import run

    from warp_afford.runner import AffordRunner

    args = run.build_parser().parse_args([
        "--device", "cpu", "--task", "close_door", "--num-objects", "4", "--replicas", "1", "--steps-per-env", "4",
        "--num-points", "128", "--no-progress", "--log-dir", out_dir, "--checkpoint-every", "1", "--distributed",
        *extra,
    ])
    env, loop, cfg, info = run.build(args)
    loop.trainer.success_gate = -1.0
    loop.trainer.rounds = 1
    loop.success_rate.fill_(0.5)
    runner = AffordRunner(env, cfg, loop=loop, log_dir=out_dir, device="cpu", checkpoint_every=1, run_info=info,
                          progress=False)
    if resume:
        runner.load(resume)
    runner.learn(iterations)
    rank = int(os.environ["RANK"])
    torch.save({
        "actor": runner.alg.get_policy().state_dict(),
        "critic": runner.alg._raw_critic.state_dict(),
        "num_samples": int(runner.alg.storage.rewards.numel()),
        "cp": loop.predictor.state_dict(),
        "objects": [o.name for o in env.scene.objects],
        "buffer": loop.buffer.state_dict(),
        "iter": runner.completed_iterations,
    }, os.path.join(out_dir, f"rank{rank}.pt"))
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


if __name__ == "__main__":
    # argv: OUT_DIR ITERATIONS [RESUME|-] [run.py flags...]
    resume = sys.argv[3] if len(sys.argv) > 3 and sys.argv[3] != "-" else None
    main(sys.argv[1], int(sys.argv[2]), resume, sys.argv[4:])
