"""Train a policy with end-to-end affordance learning (RLAfford) or one of its baselines.

    python train/run.py                                   # pull_drawer, variant 'ours', device default
    python train/run.py --task open_door --variant rl --num-envs 4096 --max-iterations 500
    python train/run.py --resume runs/pull_drawer_ours_s0/latest.pt --max-iterations 100

On a GPU the defaults are thousands of envs (the 44 shipped train objects x 93 replicas); on a
machine without one, a small CPU run (2 objects x 2 replicas, small clouds and Contact Predictor)
that says so. Checkpoints (atomic) go to ``--log-dir`` every ``--checkpoint-every`` iterations and
hold everything needed to resume; ``--resume`` continues a run (same task, objects and num_envs).

Variants: ours (E2E affordance: map in the points, MPO in the observation, MPR in the reward),
rl (point-cloud PPO), no_mpo, no_mpr, two_stage (w/o E2E: CP trained on the contacts of a fixed
pretrained policy ``--pretrained CKPT``, then frozen while PPO fine-tunes that policy), multitask
(one-hot object id; trains on the train and test objects: the paper's oracle baseline).

Several GPUs: ``torchrun --nproc_per_node=G train/run.py ...`` (or ``--distributed``): one process per
GPU, objects sharded across processes (each owns its objects' envs and contact buffers), PPO and
Contact Predictor gradients averaged; NCCL on GPUs (NVLink multicast off), gloo on CPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pull_drawer")
    p.add_argument("--variant", default="ours")
    p.add_argument("--num-envs", type=int, default=None, help="total envs (a multiple of the object count)")
    p.add_argument("--num-objects", type=int, default=None, help="use the first N objects of the set")
    p.add_argument("--replicas", type=int, default=None, help="envs per object (alternative to --num-envs)")
    p.add_argument("--objects", nargs="+", default=None, help="USD files / dirs / PartNet folders (default: shipped)")
    p.add_argument("--device", default=None, help="cuda, cuda:N or cpu (default: cuda if present)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iterations", type=int, default=None)
    p.add_argument("--steps-per-env", type=int, default=16, help="rollout length per PPO iteration")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="wall-clock budget: stop after the iteration that passes it (for equal-budget comparisons)")
    p.add_argument("--log-dir", default=None, help="default runs/<task>_<variant>_s<seed>")
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument("--resume", default=None,
                   help="checkpoint to continue from: the run's task, variant, seed, objects, envs, points, clouds and "
                        "log dir come from it (a flag that contradicts it is an error)")
    p.add_argument("--overwrite", action="store_true",
                   help="start a fresh run in a log dir that already holds one (default: refused)")
    p.add_argument("--pretrained", default=None, help="two_stage: checkpoint of a trained 'rl' policy")
    p.add_argument("--success-gate", type=float, default=0.1,
                   help="mean success above which the Contact Predictor trains (the paper's 0.1)")
    p.add_argument("--cp-every", type=int, default=1,
                   help="train the Contact Predictor every K PPO iterations once its gate is open (the reference: "
                        "1, after every iteration; K > 1 divides its cost per iteration by K; kept on resume)")
    p.add_argument("--stage1-iterations", type=int, default=50,
                   help="two_stage: iterations of stage 1 (the fixed pretrained policy's contacts train the CP)")
    p.add_argument("--buffer-capacity", type=int, default=512,
                   help="contact records per object (the paper's l = 512; random eviction, so the history it "
                        "spans shortens as replicas grow)")
    p.add_argument("--cloud-mode", default="presampled", choices=["presampled", "raycast"])
    p.add_argument("--raycast-scores", default=None, choices=["canonical", "per_step"],
                   help="--cloud-mode raycast: the CP's per-object scores of the canonical cloud carried onto each "
                        "step's points (default for a new run; as cheap as the pre-sampled maps), or the CP run on "
                        "every env's cloud every step. --resume keeps the run's own unless this is given")
    p.add_argument("--contact-source", default="physics", choices=["physics", "proxy"])
    p.add_argument("--num-points", type=int, default=None, help="object points per env (default 2048; CPU 256)")
    p.add_argument("--small-cp", action="store_true", help="narrow Contact Predictor (default on CPU)")
    p.add_argument("--cp-precision", choices=("fp32", "bf16"), default="fp32",
                   help="Contact Predictor forward passes in float32 or under bf16 autocast (CUDA only)")
    p.add_argument("--overlap-cp-update", action=argparse.BooleanOptionalAction, default=None,
                   help="train the Contact Predictor in a second thread on its own CUDA stream while PPO updates "
                        "the policy: the same results as one after the other (they share no data), in less "
                        "wall-clock where the card has room for both (H100: 1.08x env-steps/s at 4092 envs, "
                        "docs/results/README.md, session 41). Default: on for one process on CUDA, off on the CPU "
                        "(2 cores: 0.72x) and with several processes (refused there). --resume keeps the run's "
                        "setting unless this is given")
    p.add_argument("--precision", default=None, choices=["fp32", "tf32", "bf16"],
                   help="policy PointNet arithmetic on CUDA (default bf16: per-point MLP under bf16 autocast, "
                        "TF32 matmuls elsewhere); the CPU always runs fp32")
    p.add_argument("--compile-policy", action=argparse.BooleanOptionalAction, default=None,
                   help="torch.compile the policy PointNet's per-point MLP + pooling (default on CUDA: 3.1x faster "
                        "training step than eager bf16 on an H100, train/bench_policy.py; needs the Triton that "
                        "CUDA builds of torch ship and a C compiler; --no-compile-policy opts out; off by default on the CPU)")
    p.add_argument("--fused-policy", action=argparse.BooleanOptionalAction, default=None,
                   help="run the policy PointNet's per-point MLP + pooling as fused Triton kernels "
                        "(warp_afford/models/fused_pointnet.py: no per-point activations in memory; CUDA only; "
                        "default off; train/bench_fused.py measures it against torch)")
    p.add_argument("--fused-backward", choices=("fused", "gemm", "gemm_graph"), default="fused",
                   help="backward of --fused-policy: the Triton kernel, dense cuBLAS GEMMs per chunk of clouds "
                        "(warp_afford.models.fused_pointnet.gemm_backward), or those GEMMs replayed from a CUDA graph "
                        "(gemm_graph); train/bench_fused.py times them")
    p.add_argument("--policy-max-backward", choices=("auto", "dense", "critical"), default="auto",
                   help="how the compiled / eager policy PointNet records the max-pooled half's gradient in the PPO "
                        "update: autograd through the whole [B, P, 128] block (dense) or through each channel's argmax "
                        "point only (critical: warp_afford.models.pointnet.pooled_critical; the same output and weight "
                        "gradients, one third fewer FLOPs in the last per-point layer; train/bench_compile_sizes.py "
                        "--max-backward dense,critical times both). auto (the default): critical on CUDA where a "
                        f"minibatch holds at least {FAST_UPDATE_MINIBATCH} samples (704 envs x 16 steps / 8; 4092 envs: 8184), "
                        "dense otherwise (the CPU, and the 352-env minibatch of 704, where critical measured slower)")
    p.add_argument("--policy-compile-mode", choices=("default", "max-autotune-no-cudagraphs"), default="default",
                   help="torch.compile mode of the compiled policy PointNet: inductor's default, or its autotuned Triton "
                        "GEMM templates with the bias, activation and pooling work fused into their epilogues "
                        "(max-autotune-no-cudagraphs; the first call of each mini-batch size autotunes for minutes; "
                        "train/bench_compile_sizes.py --compile-mode times both)")
    p.add_argument("--policy-first-layer-kernel", action=argparse.BooleanOptionalAction, default=None,
                   help="the compiled / eager policy PointNet's first per-point layer as two memory-bound Triton kernels "
                        "(warp_afford.models.first_layer: one pass forward, one for the weight gradient, where unfused "
                        "it is a K=9 GEMM plus a ReLU pass, and a threshold pass plus a split-K GEMM; CUDA and ReLU only; "
                        "train/bench_compile_sizes.py --first-layer-kernel off,on times both). Default: on at the "
                        "minibatch sizes where --policy-max-backward auto picks critical, for a ReLU encoder with "
                        "Triton installed (with critical, 1.24-1.30x end to end at 4092 envs on an H200, session 47), "
                        "off otherwise; --no-policy-first-layer-kernel opts out")
    p.add_argument("--gemm-chunk", type=int, default=None,
                   help="clouds per chunk of the gemm / gemm_graph backward (default "
                        "warp_afford.models.fused_pointnet.GEMM_CHUNK, 1024; train/bench_fused.py --gemm-chunks)")
    p.add_argument("--fused-bwd-warps", type=int, choices=(4, 8), default=4,
                   help="warps per program of --fused-policy's Triton backward (train/bench_fused.py sweeps both)")
    p.add_argument("--fused-act", action=argparse.BooleanOptionalAction, default=None,
                   help="the fused Triton kernels only where no gradient is recorded (acting, the returns' values), "
                        "the compiled / eager encoder in the PPO update (CUDA only; default on where Triton is "
                        "installed and --fused-policy is off: acting 146 -> 104 ms per iteration at 4092 envs on an "
                        "H200; bf16 rounds slightly differently in the two, see PointNetEncoder.fused_inference; "
                        "--no-fused-act opts out)")
    p.add_argument("--encoder-activation", choices=ENCODER_ACTIVATIONS, default="relu",
                   help="activation of the policy PointNet's layers (the reference's relu, the default; lrelu or elu "
                        "still pass a gradient below 0, see docs/results sessions 36-38 on dead units). Not relu: the fused kernels "
                        "(ReLU only) are off and the compiled / eager encoder acts and trains. Part of the network: "
                        "a resumed run keeps its own (relu before this flag)")
    p.add_argument("--step-graph", choices=("whole", "split", "off"), default="split",
                   help="CUDA: the env step's post-physics part as one graph with the physics graph launched before "
                        "it (split, the default: fastest with the affordance loop, H100), the whole step as one CUDA "
                        "graph (whole), or stage by stage (off); train/bench_env.py times all three against the bare "
                        "physics (EnvCfg.step_graph)")
    p.add_argument("--minibatch-envs", type=int, default=8192,
                   help="samples per PPO minibatch at most: raises num_mini_batches above the reference's 8 when "
                        "a minibatch would hold more (its per-point activations must fit the card: about 4.4 GB "
                        "per 1000 samples of 2112 points in bf16); two runs sharing an 80 GB card: 4096")
    p.add_argument("--lr-min", type=float, default=None,
                   help="floor of the adaptive learning-rate schedule (default rsl-rl's 1e-5; the ceiling scales with "
                        "it, 1e-2 x lr_min / 1e-5). A resumed run keeps its own unless this is given; given, the "
                        "run continues from its current rate with the new floor")
    p.add_argument("--lr-max", type=float, default=None,
                   help="ceiling of the adaptive learning-rate schedule on its own (default 1e-2 x lr_min / 1e-5): "
                        "the rate is held at or below it before every optimiser step; an initial rate above it "
                        "starts at it, and --lr-min X --lr-max X fixes the rate. A resumed run keeps its own unless "
                        "this is given")
    p.add_argument("--bounds-loss-coef", type=float, default=None,
                   help="weight of a soft bound on the policy's action means, coef * mean over samples of "
                        "sum over actions of relu(|mu| - 1.1)^2, added to the PPO loss (default 0: off, as in the "
                        "reference; rl_games uses 1e-4). The env clips actions to [-1, 1], and a mean far beyond "
                        "drives its joint at full rate whatever the noise draws (Loss/mu_beyond_clip logs the "
                        "share of means beyond the clip either way). A resumed run keeps its own unless this is given")
    p.add_argument("--log-std-lr", type=float, default=None,
                   help="a fixed learning rate for the policy's std parameter, in its own optimiser group apart from "
                        "the adaptive KL schedule (default: off, the schedule's rate, as in the reference). Under the "
                        "schedule's 1e-5..1e-4 the std barely leaves 1 in a 10-minute run (warp_afford.ppo). A "
                        "resumed run keeps its own unless this is given (0 turns it off; the optimiser state is "
                        "regrouped either way)")
    p.add_argument("--sync-free-update", action=argparse.BooleanOptionalAction, default=None,
                   help="run the PPO update's mini-batch loop without device -> host reads (warp_afford.ppo: the "
                        "adaptive rate kept on the device, the losses summed there, one read per update; rsl-rl's loop "
                        "reads four or five times per mini-batch, each a wait for the card to drain). The same losses and "
                        "schedule: on the CPU it reproduces rsl-rl's update exactly; on CUDA the optimiser runs fused "
                        "(the kernel that takes a rate tensor). Off by default until timed on a GPU; not kept on resume")
    p.add_argument("--kl-schedule", choices=("minibatch", "update"), default=None,
                   help="when the adaptive learning rate changes: after every mini-batch (rsl-rl's, the default) or "
                        "once per PPO update on the whole update's KL (warp_afford.ppo). A resumed run keeps its own "
                        "unless this is given")
    p.add_argument("--value-norm", nargs="?", const="popart", default=None,
                   choices=("cumulative", "popart"),  # warp_afford.models.value_norm.VALUE_NORM_MODES (a test checks)
                   metavar="{cumulative,popart}",
                   help="train the critic on normalised returns (running mean / std of every return; "
                        "warp_afford.models.value_norm): the clipped value loss is then in units of the returns' std "
                        "instead of raw returns of up to hundreds (off by default: the reference trains on raw "
                        "returns). 'popart' (the flag alone): the critic's head is rescaled at every statistics update "
                        "so that its values stay (PopArt); 'cumulative': statistics only. A resumed run keeps "
                        "its own; given to a resumed run without it, its critic is converted (outputs kept) and the "
                        "run goes on with normalised returns (run_info's value_norm_from: the iteration)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="task field or env option, repeatable (e.g. success_fraction=0.75, episode_length=96, "
                        "robot__finger_effort=10); recorded in run_info: a resumed run keeps them and train/eval.py "
                        "evaluates with them")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--verbose", action="store_true", help="keep Warp's module-load messages")
    p.add_argument("--sync-episodes", action="store_true",
                   help="start every env's first episode at step 0 (default: random first-episode lengths, so "
                        "that a rollout holds all phases of an episode)")
    p.add_argument("--profile", action="store_true",
                   help="time act / env step / PPO update / CP update per iteration (CUDA events) -> LOG_DIR/perf.json")
    p.add_argument("--torch-profile", type=int, default=None, metavar="N",
                   help="record the N-th iteration of this run (0: its first, which holds the compiles and captures; "
                        "1 or later: a steady one) with torch.profiler, its stages labelled -> LOG_DIR/torch_profile.txt "
                        "(kernels by self and by total device time); the other iterations run unprofiled")
    p.add_argument("--distributed", action="store_true",
                   help="one process per GPU under torchrun (also detected from WORLD_SIZE > 1)")
    return p


def distributed_rank(args) -> tuple[int, int, int]:
    """(rank, local_rank, world_size) from torchrun's environment (1 process: 0, 0, 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if args.distributed and world < 2:
        raise SystemExit("--distributed needs torchrun (e.g. torchrun --nproc_per_node=2 train/run.py ...): "
                         "WORLD_SIZE is not set above 1")
    if world > 1 and getattr(args, "overlap_cp_update", False):
        raise SystemExit(f"--overlap-cp-update with WORLD_SIZE={world}: the overlapped CP update's gradient all-reduce "
                         "would race PPO's across processes; train in one process or use --no-overlap-cp-update")
    return int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")), world


def overlap_default(flag: bool | None, cpu: bool, world: int) -> bool:
    """Whether the CP update overlaps the PPO update (``--[no-]overlap-cp-update``; None: not given).
    Not given: on for one process on CUDA (measured faster there), off on the CPU and with several
    processes (where ``distributed_rank`` refuses it when asked for)."""
    if flag is not None:
        return bool(flag)
    return not cpu and world == 1


def triton_available() -> bool:
    """Whether Triton imports (CUDA builds of torch ship it): the fused PointNet kernels need it."""
    from warp_afford.models.fused_pointnet import fused_available

    return fused_available("cuda")[0]


def runner_cfg(args, num_envs: int, cpu: bool):
    """rsl-rl runner cfg for the device: (train_cfg, precision, policy_kernel).

    ``policy_kernel`` is how the policy PointNet's per-point MLP + pooling runs: ``"fused"`` (the
    Triton kernels, ``--fused-policy``), ``"compile"`` (``torch.compile``) or ``"eager"``, with
    ``"+critical-max"`` when the update's max-pooled half goes through its argmax points only
    (``--policy-max-backward critical``, or ``auto`` at minibatches of :data:`FAST_UPDATE_MINIBATCH`
    samples or more on CUDA), ``"+autotune"`` with ``--policy-compile-mode max-autotune-no-cudagraphs``,
    ``"+fl-kernel"`` with ``--policy-first-layer-kernel`` (the default at those sizes too) and
    ``"+fused-act"`` when the fused kernels act and the other path trains (``--fused-act``).

    CPU: float32, eager encoder, 2 minibatches. CUDA: bf16 per-point MLP + TF32 (``--precision``),
    ``torch.compile``d encoder (``--[no-]compile-policy``), and at least enough minibatches that
    none holds more than ``--minibatch-envs`` samples."""
    import torch

    from warp_afford.models import default_train_cfg
    from warp_afford.models.value_norm import value_norm_mode
    from warp_afford.ppo import RSL_LR_MIN

    train_cfg = default_train_cfg(num_steps_per_env=args.steps_per_env, save_interval=args.checkpoint_every)
    lr_min = getattr(args, "lr_min", None)
    if lr_min is not None:
        if not (math.isfinite(lr_min) and 0 < lr_min <= train_cfg["algorithm"]["learning_rate"]):
            raise SystemExit(f"--lr-min {lr_min:g}: give a rate > 0 and at most the initial learning rate "
                             f"{train_cfg['algorithm']['learning_rate']:g}")
        train_cfg["algorithm"]["learning_rate_min"] = float(lr_min)
    lr_max = getattr(args, "lr_max", None)
    if lr_max is not None:
        floor = train_cfg["algorithm"].get("learning_rate_min", RSL_LR_MIN)
        if not (math.isfinite(lr_max) and lr_max >= floor):
            raise SystemExit(f"--lr-max {lr_max:g}: give a rate at least the schedule's floor {floor:g} "
                             "(--lr-min, default rsl-rl's 1e-5)")
        train_cfg["algorithm"]["learning_rate_max"] = float(lr_max)
    for dest, need in (("bounds_loss_coef", "a coefficient >= 0 (0 turns the bounds loss off)"),
                       ("log_std_lr", "a rate > 0 (0 turns the std's own rate off)")):
        v = getattr(args, dest, None)  # off by default; 0 is off too, and leaves the config as before the flag
        if v is None:
            continue
        if not (math.isfinite(v) and v >= 0):
            raise SystemExit(f"--{dest.replace('_', '-')} {v:g}: give {need}")
        if v > 0:
            train_cfg["algorithm"][dest] = float(v)
    if getattr(args, "kl_schedule", None) is not None:
        train_cfg["algorithm"]["kl_schedule"] = args.kl_schedule
    if getattr(args, "sync_free_update", None):
        train_cfg["algorithm"]["sync_free"] = True
    if getattr(args, "value_norm", None):
        train_cfg["critic"]["value_normalization"] = value_norm_mode(args.value_norm)
    precision = "fp32" if cpu else (args.precision or "bf16")
    if cpu:
        train_cfg["algorithm"]["num_mini_batches"] = 2
    else:
        if precision in ("tf32", "bf16"):
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        for part in ("actor", "critic"):
            train_cfg[part]["pointnet_cfg"]["precision"] = "bf16" if precision == "bf16" else "fp32"
        # Minibatches of at most --minibatch-envs samples: the per-point activations of one
        # minibatch (samples x points x 256 channels x a few layers) must fit the card.
        samples = num_envs * args.steps_per_env
        nmb = max(train_cfg["algorithm"]["num_mini_batches"], -(-samples // max(1, args.minibatch_envs)))
        train_cfg["algorithm"]["num_mini_batches"] = nmb
    if getattr(args, "resume_num_mini_batches", None):  # as the run had them (not recomputed for this card)
        train_cfg["algorithm"]["num_mini_batches"] = args.resume_num_mini_batches
    compile_policy = (not cpu) if args.compile_policy is None else bool(args.compile_policy)
    fused = bool(args.fused_policy)
    activation = getattr(args, "encoder_activation", "relu") or "relu"
    fused_act = getattr(args, "fused_act", None)
    if activation != "relu" and (fused or fused_act):
        flag = "--fused-policy" if fused else "--fused-act"
        raise SystemExit(f"{flag} with --encoder-activation {activation}: the fused PointNet kernels implement ReLU "
                         "only (leave the flag out: the compiled / eager encoder runs)")
    if fused_act is None:  # default: on for CUDA where Triton is there (ReLU encoders)
        fused_act = not cpu and not fused and activation == "relu" and triton_available()
    fused_act = bool(fused_act) and not fused
    if cpu and (fused or fused_act):
        flag = "--fused-policy" if fused else "--fused-act"
        raise SystemExit(f"{flag} needs a CUDA device (the fused PointNet kernels are Triton GPU kernels)")
    # Session 47's fast PPO update (critical + the first-layer kernels) where its minibatches are large
    fast_update = fast_update_for(num_envs * args.steps_per_env, train_cfg["algorithm"]["num_mini_batches"],
                                  cpu=cpu, fused=fused)
    max_backward = getattr(args, "policy_max_backward", "auto") or "auto"
    if max_backward == "auto":
        max_backward = "critical" if fast_update else "dense"
    first_layer = getattr(args, "policy_first_layer_kernel", None)
    if first_layer is None:  # default: at the same minibatch sizes, where the kernels can run
        first_layer = fast_update and activation == "relu" and triton_available()
    first_layer = bool(first_layer)
    if first_layer and (cpu or activation != "relu"):
        why = "needs a CUDA device (Triton GPU kernels)" if cpu else f"implements ReLU only, not {activation}"
        raise SystemExit(f"--policy-first-layer-kernel {why} (leave the flag out: nn.Linear runs, same math)")
    compile_mode = getattr(args, "policy_compile_mode", "default")
    if compile_mode != "default" and (fused or not compile_policy):
        why = "--fused-policy runs the Triton kernels" if fused else "the policy PointNet is not compiled"
        raise SystemExit(f"--policy-compile-mode {compile_mode}: {why} (the mode applies to torch.compile's encoder; "
                         "leave the flag out, or compile it: --compile-policy)")
    for part in ("actor", "critic"):
        train_cfg[part]["pointnet_cfg"]["activation"] = activation
        train_cfg[part]["pointnet_cfg"]["compile"] = compile_policy
        train_cfg[part]["pointnet_cfg"]["fused"] = fused
        train_cfg[part]["pointnet_cfg"]["fused_inference"] = fused_act
        train_cfg[part]["pointnet_cfg"]["fused_backward"] = getattr(args, "fused_backward", "fused")
        train_cfg[part]["pointnet_cfg"]["fused_bwd_warps"] = getattr(args, "fused_bwd_warps", 4)
        train_cfg[part]["pointnet_cfg"]["gemm_chunk"] = getattr(args, "gemm_chunk", None)
        train_cfg[part]["pointnet_cfg"]["max_backward"] = max_backward
        train_cfg[part]["pointnet_cfg"]["compile_mode"] = None if compile_mode == "default" else compile_mode
        train_cfg[part]["pointnet_cfg"]["first_layer_kernel"] = first_layer
    bwd = getattr(args, "fused_backward", "fused")
    kernel = ("fused" if bwd == "fused" else f"fused-{bwd.replace('_', '-')}-bwd") if fused else (
        "compile" if compile_policy else "eager")
    if not fused and max_backward == "critical":
        kernel += "+critical-max"
    if compile_mode != "default":
        kernel += "+autotune"
    if first_layer and not fused:
        kernel += "+fl-kernel"
    return train_cfg, precision, kernel + ("+fused-act" if fused_act else "")


FAST_UPDATE_MINIBATCH = 1408
"""Samples per PPO minibatch from which ``--policy-max-backward auto`` picks ``critical`` (and with it the
first-layer kernels) on CUDA: the smallest measured size where critical + kernels beat dense. The encoder's
fwd+bwd, critical + kernels over dense: 1.27x at 1408, 1.45x at 2816, 1.46x at 4096 and 8184 (H200, session
48, ``docs/results/raw/session48/encoder``), 1.51x at 8184 and 0.95x at 704 (352 envs; H100, session 46).
The iteration at 8184 (4092 envs): 1.24-1.30x (H200, session 47). Between 704 and 1408 nothing is measured."""


def fast_update_for(samples: int, num_mini_batches: int, cpu: bool, fused: bool = False) -> bool:
    """Whether ``--policy-max-backward auto`` runs the fast PPO update: CUDA, the compiled / eager encoder
    (not ``--fused-policy``) and minibatches of at least :data:`FAST_UPDATE_MINIBATCH` of ``samples``."""
    return not cpu and not fused and samples // max(1, num_mini_batches) >= FAST_UPDATE_MINIBATCH


# run_info key -> argparse dest: the settings a resumed run takes from its checkpoint
RESUMED = {"task": "task", "variant": "variant", "seed": "seed", "num_points": "num_points", "cloud_mode": "cloud_mode",
           "contact_source": "contact_source", "buffer_capacity": "buffer_capacity", "cp_precision": "cp_precision",
           "set": "overrides", "encoder_activation": "encoder_activation"}

ENCODER_ACTIVATIONS = ("relu", "lrelu", "elu")
"""``--encoder-activation`` choices (names of :func:`warp_afford.models.pointnet._activation`)."""

RUN_OWNED = {key: f"use {flag}" for key, flag in {
    "cloud__num_points": "--num-points", "cloud__mode": "--cloud-mode", "contact_source": "--contact-source",
    "step_graph": "--step-graph", "objects": "--objects / --num-objects", "seed": "--seed",
    "num_envs": "--num-envs / --replicas", "device": "--device", "task": "--task"}.items()}
"""``--set`` keys that have their own flag (or are the run's identity), and that flag."""


def normalize_set(items) -> list[str]:
    """``--set`` items parsed, checked against :data:`RUN_OWNED` and written canonically (sorted)."""
    from warp_afford.cli import parse_set, set_items

    try:
        return set_items(parse_set(items, RUN_OWNED))
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def check_args(args) -> None:
    """Checks that need no env (before a build of many seconds): conflicting or missing inputs, and
    ``--resume``'s settings taken from its checkpoint (:func:`apply_resume`)."""
    args.overrides = normalize_set(getattr(args, "overrides", None) or [])
    if getattr(args, "cp_every", 1) < 1:
        raise SystemExit(f"--cp-every {args.cp_every}: give K >= 1 (the Contact Predictor trains every K PPO iterations)")
    if args.num_envs is not None and args.replicas is not None:
        raise SystemExit(f"--num-envs {args.num_envs} and --replicas {args.replicas}: give one of them "
                         "(num_envs = objects x replicas)")
    if args.variant == "two_stage" and args.resume is None and getattr(args, "pretrained", None) is None:
        raise SystemExit("--variant two_stage needs --pretrained CHECKPOINT (a policy trained with --variant rl "
                         "on the same task)")
    for flag, path in (("--resume", args.resume), ("--pretrained", getattr(args, "pretrained", None))):
        if path is not None and not os.path.isfile(path):
            raise SystemExit(f"{flag} {path}: no such checkpoint file")
    if args.resume is not None and not getattr(args, "resume_applied", False):
        apply_resume(args)


def apply_resume(args) -> None:
    """Take a resumed run's settings from its checkpoint's run_info: task, variant, seed, points, clouds,
    contact source, buffer, CP size and precision, rollout length, its objects and env count, and its
    log dir (unless ``--log-dir`` is given). A flag given with another value than the run's is an error
    naming both (a flag left at its default takes the run's value)."""
    import torch

    from warp_afford.models.value_norm import value_norm_mode

    ck = torch.load(args.resume, weights_only=False, map_location="cpu")
    info = ck.get("run_info") if isinstance(ck, dict) else None
    if not isinstance(info, dict) or "task" not in info:
        raise SystemExit(f"--resume {args.resume}: not a checkpoint of train/run.py (no run_info)")
    defaults = build_parser().parse_args([])
    wanted = {dest: info[key] for key, dest in RESUMED.items() if key in info}
    wanted["overrides"] = list(info.get("set") or [])  # runs from before --set had none
    train_cfg = ck.get("train_cfg") or {}
    if train_cfg.get("num_steps_per_env") is not None:
        wanted["steps_per_env"] = int(train_cfg["num_steps_per_env"])
    wanted.setdefault("encoder_activation", "relu")  # runs from before the flag: ReLU
    if "cp_small" in info:
        wanted["small_cp"] = bool(info["cp_small"])
    if "success_gate" in info:
        wanted["success_gate"] = float(info["success_gate"])
    if "cp_every" in info:
        wanted["cp_every"] = int(info["cp_every"])
    world_run, world_now = int(info.get("world_size", 1)), int(os.environ.get("WORLD_SIZE", "1"))
    if world_run != world_now:
        raise SystemExit(f"--resume {args.resume}: the run had {world_run} process(es), this one {world_now}: "
                         f"resume it with the same number of processes")
    if "num_envs" in info:
        wanted["num_envs"] = int(info["num_envs"])  # per process
    explicit = getattr(args, "explicit", None)  # None: args not from parse_args; a non-default value counts as given
    given = (lambda d: d in explicit) if explicit is not None else (lambda d: getattr(args, d) != getattr(defaults, d))
    flag = lambda d: "--set" if d == "overrides" else f"--{d.replace('_', '-')}"  # noqa: E731
    run_vn = value_norm_mode(info.get("value_norm", False))  # the critic's state dict holds its normaliser or not
    convert_vn = not run_vn and given("value_norm") and bool(args.value_norm)  # AffordPPO.load converts the critic
    if not convert_vn:
        wanted["value_norm"] = run_vn
    conflicts = [f"{flag(d)} {getattr(args, d)} (the run: {v})" for d, v in wanted.items()
                 if given(d) and getattr(args, d) != v]
    # the objects it trained on: recorded since session 14; older checkpoints: the multitask vocabulary,
    # or the single process's objects
    trained = info.get("run_objects") or info.get("object_vocab") or (info.get("objects") if world_run == 1 else None)
    per_rank = len(trained) // world_run if trained else None
    if args.replicas is not None and (per_rank is None or per_rank * args.replicas != wanted.get("num_envs")):
        conflicts.append(f"--replicas {args.replicas} (the run: {wanted.get('num_envs')} envs of {per_rank} objects "
                         "per process)")
    if args.num_objects is not None and trained and args.num_objects != len(trained):
        conflicts.append(f"--num-objects {args.num_objects} (the run: {len(trained)})")
    source = info.get("objects_source")
    if args.objects and [os.path.abspath(x) for x in args.objects] != (source or []):
        conflicts.append(f"your --objects {' '.join(args.objects)} (the run: "
                         f"{' '.join(source) if source else 'the shipped objects'})")
    if conflicts:
        raise SystemExit(f"--resume {args.resume}: " + "; ".join(conflicts) + ". Leave these flags out to continue "
                         "the run as it was, or start a new run")
    for d, v in wanted.items():
        setattr(args, d, v)
    args.value_norm_from = int(ck.get("iter", 0)) if convert_vn else info.get("value_norm_from", 0) if run_vn else None
    if convert_vn:  # a run on raw returns goes on with a normalised critic (outputs kept)
        print(f"[warp-afford] --value-norm: the run's critic learned raw returns until iteration "
              f"{args.value_norm_from}; it is converted (a fresh normaliser, the head rescaled at the first "
              "update so that its values stay) and learns normalised returns from here on", flush=True)
    if "lr_min" in info and not given("lr_min"):  # the run's floor, unless --lr-min is given (then it changes)
        args.lr_min = float(info["lr_min"])
    if info.get("lr_max") is not None and not given("lr_max"):  # likewise its ceiling
        args.lr_max = float(info["lr_max"])
    if "bounds_loss_coef" in info and not given("bounds_loss_coef"):  # likewise its bounds loss
        args.bounds_loss_coef = float(info["bounds_loss_coef"])
    if "overlap_cp_update" in info and not given("overlap_cp_update"):  # likewise how its CP update ran
        args.overlap_cp_update = bool(info["overlap_cp_update"])
    if info.get("log_std_lr") is not None and not given("log_std_lr"):  # likewise the std's own rate
        args.log_std_lr = float(info["log_std_lr"])
    if "kl_schedule" in info and not given("kl_schedule"):  # likewise the run's schedule
        args.kl_schedule = info["kl_schedule"]
    if args.raycast_scores is None:  # the maps its policy trained with, unless --raycast-scores is given
        from warp_afford.affordance.loop import trained_raycast_scores

        args.raycast_scores = trained_raycast_scores(info)
    args.replicas = None
    if source and not args.objects:
        args.objects = list(source)
    if trained:
        args.resume_objects = list(trained)
    if train_cfg.get("algorithm", {}).get("num_mini_batches") is not None:
        args.resume_num_mini_batches = int(train_cfg["algorithm"]["num_mini_batches"])
    if args.log_dir is None:
        args.log_dir = os.path.dirname(os.path.abspath(args.resume))
    args.resume_applied = True


def build(args):
    """Env, affordance loop and runner cfg from parsed args (shared with eval.py and the tests)."""
    import torch

    from warp_afford import make_env, resolve_device
    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop
    from warp_afford.assets import load_objects, shipped_split
    from warp_afford.models.value_norm import value_norm_mode
    from warp_afford.ppo import RSL_LR_MIN
    from warp_afford.tasks import get_task

    check_args(args)
    rank, local_rank, world = distributed_rank(args)
    if world > 1 and (args.device is None or str(args.device).startswith("cuda")):
        import warp as wp

        device = resolve_device(f"cuda:{local_rank}" if wp.is_cuda_available() else "cpu")
    else:
        device = resolve_device(args.device)
    cpu = device == "cpu"
    task = get_task(args.task)
    AffordanceCfg(variant=args.variant)  # validates the variant name early
    if args.objects:
        objs = load_objects(args.objects, category=task.category)  # e.g. a cabinet's doors for a door task
    elif args.variant == "multitask":  # the paper's oracle baseline trains on the train and test objects
        objs = shipped_split(task.category, "train") + shipped_split(task.category, "test")
    else:
        objs = shipped_split(task.category, "train")
    resumed = getattr(args, "resume_objects", None)
    if resumed is not None:  # --resume: the very objects the run trained on, in its order
        pool = {o.name: o for o in objs + ([] if args.objects else shipped_split(task.category, "test"))}
        missing = [n for n in resumed if n not in pool]
        if missing:
            where = f"the run's --objects {' '.join(args.objects)}" if args.objects else "the shipped set"
            raise SystemExit(f"--resume: the run trained on objects not found now: {missing[:3]} (among {where})")
        objs = [pool[n] for n in resumed]
    elif args.num_objects:
        if args.variant == "multitask" and not args.objects:  # the oracle: a share of train and of test objects
            train, test = shipped_split(task.category, "train"), shipped_split(task.category, "test")
            n_test = min(len(test), args.num_objects * len(test) // (len(train) + len(test)) or (args.num_objects > 1))
            objs = train[: args.num_objects - n_test] + test[:n_test]
        else:
            objs = objs[: args.num_objects]
    elif cpu and not args.objects:
        objs = objs[:1] + shipped_split(task.category, "test")[:1] if args.variant == "multitask" else objs[:2]
    vocab = tuple(o.name for o in objs)  # every object of the run (before sharding over processes)
    if world > 1:
        # Objects are sharded across ranks: each rank owns the envs and contact buffers of its objects,
        # so an object's DGT sees every contact made on it without any exchange of contacts.
        if len(objs) % world:
            raise SystemExit(f"{len(objs)} objects do not divide over {world} processes: pass --num-objects "
                             f"{len(objs) - len(objs) % world} (or a multiple of {world})")
        share = len(objs) // world
        objs = objs[rank * share : (rank + 1) * share]
    k = len(objs)
    if args.num_envs is not None:
        num_envs = args.num_envs
    elif args.replicas is not None:
        num_envs = k * args.replicas
    else:
        num_envs = k * (2 if cpu else max(1, 4096 // k))
    num_points = args.num_points or (256 if cpu else 2048)
    if cpu:
        print(f"[warp-afford] no GPU in use: small CPU run ({k} objects, {num_envs} envs, {num_points} points, "
              "small Contact Predictor). Pass --device cuda on a GPU machine for real training.", flush=True)
    overrides = dict(cloud__num_points=num_points, cloud__mode=args.cloud_mode, contact_source=args.contact_source)
    step_graph = getattr(args, "step_graph", "split")
    overrides["step_graph"] = {"whole": True, "split": "split", "off": False}[step_graph]
    if cpu:
        overrides["cloud__num_surface"] = 4 * num_points
    from warp_afford.cli import parse_set

    overrides.update(parse_set(args.overrides))  # --set: task fields and env options (recorded in run_info)
    env = make_env(args.task, num_envs, device=device, seed=args.seed + 7919 * rank, objects=objs, **overrides)
    raycast_scores = args.raycast_scores or "canonical"  # a resumed run's own: apply_resume
    acfg = AffordanceCfg(variant=args.variant, cp_small=args.small_cp or cpu, cp_precision=args.cp_precision,
                         object_vocab=vocab if args.variant == "multitask" else None,
                         buffer_capacity=args.buffer_capacity, raycast_scores=raycast_scores)
    acfg.success_gate = args.success_gate
    acfg.cp_every = int(getattr(args, "cp_every", 1))
    acfg.overlap_update = overlap_default(getattr(args, "overlap_cp_update", None), cpu, world)
    if cpu:
        acfg.objects_per_batch = min(acfg.objects_per_batch, k)
    torch.manual_seed(args.seed)  # the Contact Predictor's initial weights (the same on every rank)
    loop = AffordanceLoop(env, acfg, seed=args.seed)
    torch.manual_seed(args.seed + 7919 * rank)  # the policy's initial weights; decorrelated action noise across ranks
    train_cfg, precision, policy_kernel = runner_cfg(args, num_envs, cpu)
    info = dict(task=args.task, variant=args.variant, seed=args.seed, num_envs=num_envs, device=device, world_size=world,
                objects=[o.name for o in objs], num_points=num_points, cloud_mode=args.cloud_mode, cp_small=acfg.cp_small,
                cp_precision=acfg.cp_precision, buffer_capacity=acfg.buffer_capacity, success_gate=acfg.success_gate,
                cp_every=acfg.cp_every, raycast_scores=acfg.raycast_scores, overlap_cp_update=acfg.overlap_update,
                contact_source=args.contact_source, precision=precision, policy_kernel=policy_kernel,
                encoder_activation=train_cfg["actor"]["pointnet_cfg"]["activation"],
                num_mini_batches=train_cfg["algorithm"]["num_mini_batches"], set=list(args.overrides),
                lr_min=float(train_cfg["algorithm"].get("learning_rate_min", RSL_LR_MIN)),
                lr_max=train_cfg["algorithm"].get("learning_rate_max"),
                kl_schedule=train_cfg["algorithm"].get("kl_schedule", "minibatch"),
                bounds_loss_coef=float(train_cfg["algorithm"].get("bounds_loss_coef", 0.0)),
                log_std_lr=train_cfg["algorithm"].get("log_std_lr"),
                value_norm=value_norm_mode(train_cfg["critic"].get("value_normalization", False)) or False)
    if info["value_norm"]:  # the iteration it began at (0, or where a raw-critic run was converted)
        info["value_norm_from"] = getattr(args, "value_norm_from", None) or 0
    info["run_objects"] = list(vocab)  # every process's objects: eval.py's train split
    info["objects_source"] = [os.path.abspath(x) for x in args.objects] if args.objects else None
    if args.variant == "multitask":
        info["object_vocab"] = list(vocab)
    return env, loop, train_cfg, info


def parse_args(argv=None) -> argparse.Namespace:
    """Parsed args with ``explicit``: the dests given on the command line (a resumed run keeps its
    own settings for every flag not given)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    probe = build_parser()
    for action in probe._actions:
        action.default = argparse.SUPPRESS
    args.explicit = set(vars(probe.parse_args(argv)))
    return args


def main(argv=None):
    args = parse_args(argv)
    import warp as wp

    wp.config.quiet = not args.verbose
    from warp_afford.runner import AffordRunner

    check_args(args)  # before the env build: a resumed run's settings, conflicting flags, missing files
    if args.torch_profile is not None and args.max_iterations is not None:
        _check_torch_profile(args.torch_profile, args.max_iterations)  # the default length needs the device
    log_dir = args.log_dir or os.path.join("runs", f"{args.task}_{args.variant}_s{args.seed}")
    if args.resume is None and os.path.isfile(os.path.join(log_dir, "latest.pt")):
        if not args.overwrite:
            raise SystemExit(f"{log_dir} already holds a run (latest.pt): continue it with --resume "
                             f"{os.path.join(log_dir, 'latest.pt')}, pick another --log-dir, or pass --overwrite")
        if int(os.environ.get("RANK", "0")) == 0:
            _clear_run_dir(log_dir)
    env, loop, train_cfg, info = build(args)
    cpu = info["device"] == "cpu"
    iters = args.max_iterations if args.max_iterations is not None else (3 if cpu else 1500)
    os.makedirs(log_dir, exist_ok=True)
    if int(os.environ.get("RANK", "0")) == 0:
        with open(os.path.join(log_dir, "run_info.json"), "w") as f:
            json.dump(info, f, indent=1)

    two_stage = args.variant == "two_stage" and args.resume is None
    if two_stage:
        pretrained = _load_pretrained(args.pretrained, args.task, info["device"], info.get("value_norm") or None)
        stage1 = _stage1_path(log_dir)
        if not _restore_stage1(stage1, env, loop, args, info, train_cfg):
            _two_stage_collect(env, loop, train_cfg, args, pretrained)
            _save_stage1(stage1, env, loop, args, info, train_cfg)

    runner = AffordRunner(env, train_cfg, loop=loop, log_dir=log_dir, device=info["device"],
                          checkpoint_every=args.checkpoint_every, run_info=info, progress=not args.no_progress,
                          max_seconds=None if args.max_minutes is None else 60.0 * args.max_minutes)
    runner.profile = args.profile
    if args.torch_profile is not None:
        _check_torch_profile(args.torch_profile, iters)
        runner.torch_profile_iteration = args.torch_profile
    if two_stage:
        _two_stage_finetune_init(runner, env, pretrained)
    if args.resume:
        runner.load(args.resume)
        print(f"[warp-afford] resumed from {args.resume} at iteration {runner.completed_iterations}", flush=True)
    # A fresh run starts the envs out of phase (random first-episode lengths); a resumed one continues.
    runner.learn(iters, init_at_random_ep_len=args.resume is None and not args.sync_episodes)
    print(f"[warp-afford] done: {runner.completed_iterations} iterations; checkpoints and logs in {log_dir}")
    return runner


def _check_torch_profile(n: int, iters: int) -> None:
    if not 0 <= n < iters:
        raise SystemExit(f"--torch-profile {n}: give an iteration of this run, 0 to {iters - 1} (it runs {iters} "
                         "iterations: --max-iterations)")


def _load_pretrained(path, task: str, device: str, value_norm: str | None = None) -> dict:
    """The two-stage variant's pretrained checkpoint: a ``--variant rl`` policy of the same task, with
    the same ``--value-norm`` setting (its critic is fine-tuned: normalised or raw outputs)."""
    import torch

    if not path:
        raise SystemExit("--variant two_stage needs --pretrained CHECKPOINT (a policy trained with --variant rl "
                         "on the same task): it collects the contacts of stage 1 and is fine-tuned in stage 2")
    if not os.path.isfile(path):
        raise SystemExit(f"--pretrained {path}: no such checkpoint")
    from warp_afford.models.value_norm import value_norm_mode

    d = torch.load(path, weights_only=False, map_location=device)
    ri = d.get("run_info") or {}
    if ri.get("variant", "rl") != "rl" or ri.get("task", task) != task:
        raise SystemExit(f"--pretrained {path} was trained with --task {ri.get('task')} --variant {ri.get('variant')}; "
                         f"two_stage needs a --variant rl policy of --task {task}")
    have = value_norm_mode(ri.get("value_norm", False))
    if have != value_norm:
        name = lambda m: f"with --value-norm {m}" if m else "without --value-norm"  # noqa: E731
        raise SystemExit(f"--pretrained {path} was trained {name(have)} and this two_stage run is {name(value_norm)}: "
                         "its critic is fine-tuned, so give both runs the same --value-norm (or neither)")
    return d


def _stage1_obs(obs):
    """The pretrained 'rl' policy's view of an observation: affordance channel of the cloud zeroed
    (an 'rl' policy is trained with it at zero). A copy: the env's buffers are not touched."""
    from warp_afford.clouds import CH_AFFORDANCE

    obs = obs.clone()
    obs["points"][..., CH_AFFORDANCE] = 0.0
    return obs


def _two_stage_collect(env, loop, train_cfg, args, pretrained: dict):
    """Stage 1 of w/o E2E (VA module trained upon a fixed pretrained MA module): roll out the fixed
    'rl' policy in the observation it was trained on (no MPO, no MPR, zero affordance channel), with
    the envs' episodes out of phase; fill the contact buffers and update the CP after every
    iteration, its loss weighted by each object's success rate over all stage-1 episodes (the policy
    is fixed); then freeze the CP. Exits with an error if the CP was never updated (the pretrained
    policy's mean success never passed the gate): a frozen untrained CP would make the ablation void."""
    import torch

    from warp_afford.runner import AffordRunner, randomize_episode_phase

    use_mpo, extra_reward = env.use_mpo, env.extra_reward
    env.use_mpo, env.extra_reward = False, None  # the pretrained policy's observation and reward
    pre = AffordRunner(env, train_cfg, loop=None, log_dir=None, device=str(env.device), progress=False)
    pre.alg.load(pretrained, {"actor": True}, strict=True)
    policy = pre.get_inference_policy(str(env.device))
    randomize_episode_phase(env)
    obs = env.get_observations()
    stats = {}
    for it in range(args.stage1_iterations):
        with torch.inference_mode():
            for _ in range(train_cfg["num_steps_per_env"]):
                obs, _, dones, extras = env.step(policy(_stage1_obs(obs)))
                loop.on_episode_end(dones, extras["success"])
        stats = loop.update(it, cumulative_success=True)
    mean_sr = float(loop.success_rate.mean())
    print(f"[warp-afford] two_stage: stage 1 done ({args.stage1_iterations} iterations, {loop.num_cp_updates} CP "
          f"updates, mean success {mean_sr:.3f}), {stats}", flush=True)
    if loop.num_cp_updates == 0:
        raise SystemExit(f"two_stage: the Contact Predictor was never trained in stage 1: the pretrained policy's mean "
                         f"success {mean_sr:.3f} did not pass the gate ({loop.cfg.success_gate}) in "
                         f"{args.stage1_iterations} iterations. Pass a better --pretrained policy or more "
                         "--stage1-iterations")
    loop.freeze()
    env.use_mpo, env.extra_reward = use_mpo, extra_reward
    env.reset()


def _clear_run_dir(log_dir: str) -> None:
    """--overwrite: remove the old run's checkpoints, logs and records from ``log_dir`` (a matching
    two_stage ``stage1*.pt`` is kept: it is keyed by its settings and refused if they differ)."""
    import glob

    for pattern in ("latest.pt", "model_*.pt", "events.out.tfevents.*", "run_info.json", "perf.json"):
        for f in glob.glob(os.path.join(log_dir, pattern)):
            os.remove(f)


def _stage1_path(log_dir: str) -> str:
    """Where stage 1 of two_stage leaves its result (one file per process under torch.distributed)."""
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    return os.path.join(log_dir, "stage1.pt" if world == 1 else f"stage1_rank{rank}.pt")


def _stage1_key(args, info: dict, train_cfg: dict) -> dict:
    """What a saved stage 1 must match to stand in for a new one: the run's settings, its rollout
    length, the stage-1 iterations and the pretrained checkpoint (path and content)."""
    import hashlib

    with open(args.pretrained, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    return dict(run_info=info, pretrained=os.path.abspath(args.pretrained), pretrained_sha256=digest,
                stage1_iterations=args.stage1_iterations, num_steps_per_env=int(train_cfg["num_steps_per_env"]))


def _save_stage1(path: str, env, loop, args, info: dict, train_cfg: dict):
    """Stage 1's end state (frozen CP and contact buffers, env, RNG), written atomically, so that a
    two_stage run stopped in stage 2 before its first checkpoint does not repeat stage 1."""
    import torch

    from warp_afford.runner import _rng_state, atomic_save

    atomic_save(dict(key=_stage1_key(args, info, train_cfg), affordance=loop.state_dict(), env=env.state_dict(),
                     rng=_rng_state(torch.device(env.device)), num_cp_updates=loop.num_cp_updates), path)


def _restore_stage1(path: str, env, loop, args, info: dict, train_cfg: dict) -> bool:
    """Load a saved stage 1 of this very run (same settings, same --pretrained, same
    --stage1-iterations) instead of repeating it; the run then continues exactly as the one that
    wrote it. False when there is none (under torch.distributed: when any process's file is
    missing, so that every process decides alike); an error when it belongs to a different run."""
    import torch

    from warp_afford.runner import _set_rng_state, _to_device

    world = int(os.environ.get("WORLD_SIZE", "1"))
    files = [path] if world == 1 else [os.path.join(os.path.dirname(path), f"stage1_rank{r}.pt") for r in range(world)]
    if not all(os.path.isfile(f) for f in files):
        return False
    d = torch.load(path, weights_only=False, map_location=str(env.device))
    want, have = _stage1_key(args, info, train_cfg), d.get("key", {})
    if have != want:
        diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        if "run_info" in diff:
            ri_w, ri_h = want["run_info"], have.get("run_info") or {}
            diff = [k for k in diff if k != "run_info"] + sorted(
                k for k in set(ri_w) | set(ri_h) if ri_w.get(k) != ri_h.get(k))
        raise SystemExit(f"two_stage: {path} holds the stage 1 of a different run (differs in: {', '.join(diff)}); "
                         "pass another --log-dir, or delete that file to run stage 1 again")
    loop.load_state_dict(_to_device(d["affordance"], env.device))
    loop.num_cp_updates = int(d["num_cp_updates"])
    env.load_state_dict(_to_device(d["env"], env.device))
    _set_rng_state(d["rng"], torch.device(env.device))
    print(f"[warp-afford] two_stage: stage 1 restored from {path} ({loop.num_cp_updates} CP updates)", flush=True)
    return True


def _two_stage_finetune_init(runner, env, pretrained: dict):
    """Stage 2 starts from the pretrained policy (the paper fine-tunes the MA module on the frozen VA
    module): actor and critic weights (and the action std) copied, the MPO inputs given zero weight;
    a fresh optimiser."""
    from warp_afford.finetune import widen_state_dict

    mpo = env.policy_obs_slices()["mpo"]
    alg = runner.alg
    for key, model in (("actor_state_dict", alg._raw_actor), ("critic_state_dict", alg._raw_critic)):
        model.load_state_dict(widen_state_dict(pretrained[key], model.state_dict(), mpo.start, mpo.stop - mpo.start),
                              strict=True)


if __name__ == "__main__":
    from warp_afford.cli import run_cli

    run_cli(main)
