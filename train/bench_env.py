"""Benchmark: full env step vs bare physics step of the same scene, build time, GPU memory.

    python train/bench_env.py --task pull_drawer --num-envs 4096 [--objects 44] [--steps 200] --out bench.json

Measures, in one process and one scene:
- ``env_sps``: env steps/s of ``AffordEnv.step`` with a random policy (clouds, rewards, resets, obs),
- ``physics_sps``: env steps/s of the bare Newton/MuJoCo Warp substeps alone (same CUDA graph), driven
  by the same random-action PD control (so the solver does the same work as in the env),
- ``ratio`` = physics_sps / env_sps (goal <= 1.2 for the task env; the cloud mode is reported); on
  CUDA the env step of ``ratio`` runs as one CUDA graph (``step_graph=True``; ``step_graph``: whether
  its verified capture is in use; the env's default since session 17 is the split graph below)
  with its torch stages compiled (``compiled_stages``); ``uncompiled_ratio`` is the same graph with
  the torch stages op by op (the A/B of ``EnvCfg.compile_stages``), ``eager_ratio`` the step
  without the graph, and ``split_graph_ratio`` the step with only its post-physics part as a graph
  (``EnvCfg.step_graph="split"``); physics, graph and eager steps are timed in ``--rounds`` alternating rounds
  (3 on CUDA) and the ratios are of the medians (``round_ms_per_step`` lists every round);
  ``physics_torch_graph_sps`` is the bare physics captured the way the whole-step graph captures
  it (torch graph + external Warp capture), to tell whether that route slows the physics,
- scene build time (Newton model + SolverMuJoCo, and the whole make_env),
- GPU memory in use on the device after the build (``torch.cuda.mem_get_info``: includes Warp's pool),
- a per-stage profile of the eager env step (CUDA events: actions, physics, checks+contacts, hooks,
  reward+resets, observations).
``--loop ours`` attaches the training's affordance loop (contact-buffer insert, affordance map,
MPO: the "hooks" stage of the profile) so that contact extraction plus buffer insertion per step
is measured as training runs it.
``--kernels`` adds the 25 most expensive GPU kernels of 10 graph env steps, 10 eager env steps and 10 bare physics
steps (torch.profiler; Warp's and MuJoCo Warp's kernels are listed with torch's), to say which
kernels make up the env's overhead.
``--distinct N`` uses N procedural objects (``generate_set``) instead of the shipped set, e.g.
``--distinct 1024 --num-envs 4096`` for the memory test at 1024 distinct objects x 4 replicas.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def parse_overrides(items: list[str], parser: argparse.ArgumentParser) -> dict:
    """``["a__b=1", "c=fixed"]`` -> ``{"a__b": 1, "c": "fixed"}`` (values as Python literals where
    they parse as one); a malformed item is a parser error naming it."""
    from warp_afford.cli import parse_set

    try:
        return parse_set(items, owned={"cloud__mode": "use --cloud-mode"})
    except ValueError as exc:
        parser.error(str(exc))


def kernel_table(fn, steps: int, cuda: bool, rows: int = 25) -> tuple[str, float | None]:
    """torch.profiler's table of the ``rows`` most expensive kernels (device time) of ``fn(steps)``,
    and the summed self device time of all kernels per step [ms] (None on the CPU)."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    if cuda:
        torch.cuda.synchronize()
    with profile(activities=acts) as prof:
        fn(steps)
        if cuda:
            torch.cuda.synchronize()
    avg = prof.key_averages()
    table = avg.table(sort_by="cuda_time_total" if cuda else "cpu_time_total", row_limit=rows,
                      max_name_column_width=140)
    print(table, flush=True)
    total = sum(getattr(e, "self_device_time_total", 0.0) for e in avg) / 1e3 / steps if cuda else None
    return table, total


def torch_graph_physics(env, E: int):
    """The bare physics step (actions stage + substeps) captured the way the env's whole-step graph
    captures it: torch drives the CUDA graph, Warp / Newton launch into it through an external Warp
    capture. Returns ``run(steps)``; timing it against the Warp-captured physics graph tells whether
    that route itself makes the physics slower (CUDA only)."""
    import torch

    dev = env.device
    with torch.inference_mode(False):
        a_static = torch.zeros((E, env.num_actions), dtype=torch.float32, device=dev)
    snap = env._snapshot()
    stream = torch.cuda.Stream(device=dev)
    stream.wait_stream(torch.cuda.current_stream(dev))

    def physics():
        env._stage("apply_actions")(a_static)
        env._substeps()

    graph, wp_graph, _ = env._capture(physics, stream)  # the env's own capture route
    env._restore(snap)
    gen = torch.Generator(device=dev).manual_seed(1)

    def run(steps):
        for _ in range(steps):
            a_static.copy_(torch.rand(E, env.num_actions, generator=gen, device=dev) * 2 - 1)
            graph.replay()

    run.keep = (graph, wp_graph)  # from now on: the Warp record owns the memory the graph replays
    return run


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="pull_drawer")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--objects", type=int, default=44, help="number of shipped train objects to use")
    p.add_argument("--distinct", type=int, default=0, help="use this many procedural objects instead")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--device", default=None)
    p.add_argument("--cloud-mode", default="presampled")
    p.add_argument("--loop", default=None, metavar="VARIANT",
                   help="attach the training's affordance loop of this variant (e.g. ours): the step then also "
                        "inserts contacts into the buffers and refreshes the affordance map and MPO, as in training")
    p.add_argument("--rounds", type=int, default=None,
                   help="timing rounds of physics / graph env / eager env, alternating; the medians give the ratios "
                        "(default 3 on CUDA, 1 on the CPU): one short run is at the mercy of clocks and order")
    p.add_argument("--cloud-threads", default=None, choices=("1", "2", "tile"),
                   help="threads per point of the cloud kernel, or 'tile' (default "
                        "kernels.pointcloud.POLICY_CLOUD_THREADS_PER_POINT)")
    p.add_argument("--stage-ab", action="store_true",
                   help="CUDA: also time the graph step with each compiled torch stage left out in turn "
                        "(leave_one_out_ratio: which stage's compiled kernels help or hurt)")
    p.add_argument("--kernels", action="store_true",
                   help="list the most expensive GPU kernels of eager env steps vs bare physics steps (torch.profiler)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="an env override passed to make_env, e.g. --set cloud__raycast_framing=fixed "
                        "(repeatable; VALUE read as a Python literal where it is one, else as a string)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    overrides = parse_overrides(args.overrides, p)

    import torch
    import warp as wp

    import warp_afford.kernels.pointcloud as pointcloud
    from warp_afford import make_env, resolve_device
    from warp_afford.tasks import get_task

    if args.cloud_threads is not None:
        ct = args.cloud_threads
        pointcloud.POLICY_CLOUD_THREADS_PER_POINT = ct if ct == "tile" else int(ct)

    device = resolve_device(args.device)
    cuda = device.startswith("cuda")
    task = get_task(args.task)
    if args.distinct:
        from warp_afford.assets.procedural import generate_set

        objs = generate_set(task.category, args.distinct, seed=12345)
    else:
        from warp_afford.assets import shipped_split

        objs = shipped_split(task.category, "train")[: args.objects]
    k = len(objs)
    n = max(1, args.num_envs // k)
    E = k * n
    if cuda:
        torch.cuda.synchronize()
        free0, total = torch.cuda.mem_get_info()
    t0 = time.perf_counter()
    env = make_env(args.task, E, device=device, objects=objs, cloud__mode=args.cloud_mode, **overrides)
    if args.loop:
        from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop

        AffordanceLoop(env, AffordanceCfg(variant=args.loop, cp_small=not cuda))  # registers its step hooks
    if cuda:
        torch.cuda.synchronize()
    t_build = time.perf_counter() - t0
    mem_used = None
    if cuda:
        free1, _ = torch.cuda.mem_get_info()
        mem_used = (free0 - free1) / 2**30

    gen = torch.Generator(device=env.device).manual_seed(0)

    def run_env(steps):
        for _ in range(steps):
            a = torch.rand(E, env.num_actions, generator=gen, device=env.device) * 2 - 1
            env.step(a)

    def run_physics(steps):
        # The bare Newton step of the same scene under the same kind of control: the random
        # actions become PD targets (step 1 of the env step, a few elementwise ops), then the
        # MuJoCo Warp substeps. Without the control the arm hangs still, the solver converges in
        # fewer iterations and the ratio is meaningless (2x off at 16k envs on an H100).
        for _ in range(steps):
            a = torch.rand(E, env.num_actions, generator=gen, device=env.device) * 2 - 1
            env._stage("apply_actions")(a)  # as the env step runs it (compiled on CUDA)
            env._simulate()

    def timed(fn, steps):
        fn(5)  # warm-up (graph capture, module loads)
        if cuda:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn(steps)
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - t

    # Alternating rounds (physics, env graph, env eager, ...): the order and the clock ramp of one
    # pass otherwise bias whichever runs first; the ratios are of the per-kind medians.
    rounds = args.rounds or (3 if cuda else 1)
    if rounds < 1:
        raise SystemExit(f"--rounds must be >= 1, got {rounds}")
    # the step modes of every round (EnvCfg.step_graph): the whole step as one verified CUDA graph;
    # on CUDA also stage by stage (op by op where not compiled) and the split graph (actions + the
    # physics graph launched, the rest one graph); each switch recaptures
    modes = {"env": True, "eager": False, "split": "split"} if cuda else {"env": True}
    times: dict[str, list] = {"physics": [], "env": [], "eager": [], "split": []}
    print(f"[bench_env] built {E} envs in {t_build:.1f} s", flush=True)
    for r in range(rounds):
        times["physics"].append(timed(run_physics, args.steps))
        for kind, mode in modes.items():
            env.cfg.step_graph = mode
            times[kind].append(timed(run_env, args.steps))
        env.cfg.step_graph = True
        # progress (a run cut short by a time limit still says what it measured)
        print(f"[bench_env] round {r}: ms/step " + ", ".join(
            f"{k} {1e3 * v[-1] / args.steps:.3f}" for k, v in times.items() if v), flush=True)
    med = {k: statistics.median(v) if v else None for k, v in times.items()}
    t_phys, t_env, t_eager, t_split = med["physics"], med["env"], med["eager"], med["split"]
    graph_active = env._step_graph is not None and bool(env.cfg.step_graph)
    compiled = env.compiled_stages
    t_plain = t_single = None
    if cuda and compiled:  # A/B in the same run: the same graph with the torch stages not compiled
        env.set_compile_stages(False)
        t_plain = timed(run_env, args.steps)
        env.set_compile_stages(True)
    t_phys_tg = phys_tg_error = None
    if cuda:  # physics through the env graph's capture route (torch graph + external Warp capture)
        try:
            t_phys_tg = timed(torch_graph_physics(env, E), args.steps)
            print(f"[bench_env] physics in a torch-driven graph: {1e3 * t_phys_tg / args.steps:.3f} ms/step", flush=True)
        except Exception as exc:  # a diagnostic: say why and go on
            phys_tg_error = repr(exc)[:300]
            print(f"[bench_env] torch-graph physics failed: {phys_tg_error}", flush=True)
    leave_one_out = None
    if cuda and compiled and args.stage_ab:
        leave_one_out = {}
        for name in env.STAGES:
            env.set_compile_stages(tuple(x for x in env.STAGES if x != name))
            leave_one_out[name] = timed(run_env, args.steps) / t_phys
            print(f"[bench_env] {name} not compiled: ratio {leave_one_out[name]:.3f}", flush=True)
        env.set_compile_stages(True)
    if cuda and graph_active and env.cfg.step_graph_buffers == 2:  # A/B: one graph (the cloud copied per step)
        env.cfg.step_graph_buffers = 1
        env.invalidate_step_graph()
        t_single = timed(run_env, args.steps)
        env.cfg.step_graph_buffers = 2
        env.invalidate_step_graph()
    kernels = kernel_ms = None
    if args.kernels:  # kernels of 10 graph steps (the graph's nodes are profiled too), eager steps, physics steps
        env.cfg.step_graph = True
        tables = {"env_graph": kernel_table(run_env, 10, cuda)}
        env.cfg.step_graph = False
        tables["env_eager"] = kernel_table(run_env, 10, cuda)
        tables["physics"] = kernel_table(run_physics, 10, cuda)
        kernels = {k: v[0] for k, v in tables.items()}
        kernel_ms = {k: v[1] for k, v in tables.items()}
    env.cfg.step_graph = False
    env.enable_profile()
    run_env(min(args.steps, 50))
    profile = env.profile_report()
    env.enable_profile(False)
    res = dict(
        task=args.task, loop=args.loop, device=device, card=torch.cuda.get_device_name() if cuda else "cpu",
        num_envs=E, objects=k, replicas=n, cloud_mode=args.cloud_mode, overrides=overrides, steps=args.steps,
        build_s=t_build, gpu_mem_gib=mem_used, nconmax=env.scene.nconmax, njmax=env.scene.njmax,
        env_sps=E * args.steps / t_env, physics_sps=E * args.steps / t_phys,
        ratio=t_env / t_phys, step_graph=graph_active, step_graph_verify_diff=env.step_graph_verify_diff,
        compiled_stages=compiled,
        uncompiled_env_sps=None if t_plain is None else E * args.steps / t_plain,
        uncompiled_ratio=None if t_plain is None else t_plain / t_phys,
        physics_torch_graph_sps=None if t_phys_tg is None else E * args.steps / t_phys_tg,
        physics_torch_graph_error=phys_tg_error,
        leave_one_out_ratio=leave_one_out,
        single_buffer_env_sps=None if t_single is None else E * args.steps / t_single,
        eager_env_sps=None if t_eager is None else E * args.steps / t_eager,
        eager_ratio=None if t_eager is None else t_eager / t_phys,
        split_graph_env_sps=None if t_split is None else E * args.steps / t_split,
        split_graph_ratio=None if t_split is None else t_split / t_phys,
        rounds=rounds, round_ms_per_step={k: [1e3 * t / args.steps for t in v] for k, v in times.items()},
        profile_ms_per_step=profile, kernel_ms_per_step=kernel_ms, kernels_per_10_steps=kernels,
        nonfinite_resets=int(env.num_nonfinite_resets), overflow_resets=int(env.num_overflow_resets),
        cloud_threads_per_point=pointcloud.POLICY_CLOUD_THREADS_PER_POINT,
        warp=wp.__version__, torch=torch.__version__,
    )
    print(json.dumps(res, indent=1))
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(res) + "\n")
    return res


if __name__ == "__main__":
    main()
