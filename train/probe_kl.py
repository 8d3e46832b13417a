"""How far one PPO update moves a trained policy, per learning rate and loss: the KL that the
adaptive schedule (desired_kl 0.008, floor 1e-5) tries to hold.

Session 34's resumed pull_drawer runs ended 16-54 % of their updates at rsl-rl's learning-rate floor
(1e-5) while the mean KL the schedule saw there was ~0.015, higher than at larger rates (~0.008).
This probe measures one update directly (it found that the rate rises within each update before
the schedule cuts it back to the floor: docs/results, session 34). From one checkpoint it builds
the envs (the run's train objects x ``--replicas``, the checkpoint's Contact Predictor scoring
them, frozen), lets the policy act for ``--warmup`` rollouts (no update) so that the envs leave
their reset states, collects one rollout of the run's length, and then runs the run's PPO update
on that same rollout from the same weights and optimiser state once per setting:

- ``adaptive``: the run's own schedule (rsl-rl's per mini-batch, or ``--kl-schedule update``) from
  the checkpoint's learning rate (what training did);
- ``fixed`` at each of ``--lrs`` with each ``--value-coefs`` (0 takes the critic's loss out: what
  its gradients through the encoder the actor and critic share do to the policy's move).

Before the settings it reports what the update starts from (:func:`update_start`): the value
targets' scale, the critic's error against them and the share of samples beyond the clipped value
loss's clip, and the gradient norms of the policy and value losses on the shared encoder and on
each head, with the factor rsl-rl's gradient clipping scales the actor's group by.

For each setting it reports the KL between the rollout's action distributions and the updated policy's over
every sample (mean and p95), the mean |delta mu| of the action means, the learning rate of every
optimiser step (``minibatch_lr``), and for ``adaptive`` the KL each mini-batch's schedule decision saw
(``minibatch_kl``, cumulative since the rollout) and the learning rate it ended at. Every setting
sees the same mini-batch order (torch's RNG is re-seeded before each). Figures go to ``--out`` as JSON and Markdown.

    python train/probe_kl.py --checkpoint runs/pull_drawer_rl_s3/latest.pt --device cpu --replicas 2 \\
        --lrs 1e-5,1e-4,3e-4 --value-coefs 2,0 --out probe_kl/rl_s3

On the CPU the policy runs in float32 (the bf16 paths are CUDA only), and with fewer envs than the
run's (``--replicas``; the mini-batch count stays the run's, so mini-batches are smaller): the probe
measures the update's step, not the training's throughput.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def parse_floats(text: str, name: str) -> list[float]:
    """``"1e-5,3e-4"`` -> [1e-05, 0.0003]; an error naming ``name`` for anything else."""
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            v = float(part)
        except ValueError:
            raise SystemExit(f"{name} {text!r}: {part!r} is not a number (give a comma-separated list, e.g. 1e-5,3e-4)")
        if not math.isfinite(v) or v < 0:
            raise SystemExit(f"{name} {text!r}: {part!r} must be a finite number >= 0")
        out.append(v)
    return out


def settings(ck_lr: float, lrs: list[float], value_coefs: list[float], run_value_coef: float) -> list[dict]:
    """The updates to run: the run's adaptive one, then fixed rates x value-loss coefficients."""
    out = [dict(name="adaptive", schedule="adaptive", lr=float(ck_lr), value_coef=float(run_value_coef))]  # the run's
    for vc in value_coefs:
        for lr in lrs:
            out.append(dict(name=f"fixed lr={lr:g} vc={vc:g}", schedule="fixed", lr=float(lr), value_coef=float(vc)))
    return out


def distribution_kl(alg, storage, chunk: int = 256) -> dict:
    """KL(rollout distribution || current policy) over every stored sample (``AffordPPO.rollout_divergence``
    in chunks), and mean |delta mu|."""
    import torch

    n = storage.rewards.numel()
    parts = [alg.rollout_divergence(torch.arange(s, min(s + chunk, n), device=storage.rewards.device), storage)
             for s in range(0, n, chunk)]
    kl = torch.cat([p[0] for p in parts])
    d = torch.cat([p[1] for p in parts])
    return dict(kl_mean=float(kl.mean()), kl_p95=float(torch.quantile(kl, 0.95)), kl_max=float(kl.max()),
                dmu_mean=float(d.mean()), samples=int(kl.numel()))


def action_mean_saturation(storage, valid) -> dict:
    """How far the rollout's Gaussian means sit beyond the env's action clip [-1, 1].

    ``storage.distribution_params``: (mu, std), each ``[T, N, A]``; ``valid``: ``[T, N, 1]`` bool (the
    transitions that train). Returns ``mu_beyond_clip`` (share of valid mean components with |mu| > 1),
    ``mu_beyond_clip_per_dim`` (``[A]``, as a list), ``mu_abs_p95`` and ``action_std_mean``; {} when the
    storage holds no distribution parameters."""
    import torch

    params = getattr(storage, "distribution_params", None)
    if not params or len(params) < 2:
        return {}
    mu, std = params[0].detach().double(), params[1].detach().double()
    keep = valid.reshape(mu.shape[:2]).to(mu.device)
    mu, std = mu[keep], std[keep]  # [valid transitions, A]
    if mu.numel() == 0:
        return dict(mu_beyond_clip=float("nan"), mu_beyond_clip_per_dim=[float("nan")] * int(params[0].shape[-1]),
                    mu_abs_p95=float("nan"), action_std_mean=float("nan"))
    beyond = mu.abs() > 1.0
    return dict(mu_beyond_clip=float(beyond.double().mean()),
                mu_beyond_clip_per_dim=[float(x) for x in beyond.double().mean(0)],
                mu_abs_p95=float(torch.quantile(mu.abs().flatten().float(), 0.95)),
                action_std_mean=float(std.mean()))


def update_start(alg, storage) -> dict:
    """What an update of ``alg`` starts from on ``storage`` (a copy is used; no optimiser step):

    - the value targets over every valid transition, in the units the critic learns (normalised with
      ``--value-norm``): ``return_mean``, ``return_std``, ``return_absmax``, the critic's error
      ``value_rmse`` = RMS(returns - values), and ``beyond_clip``, the share of samples whose error
      exceeds the clipped value loss's clip (rsl-rl moves a value at most that far per update towards
      its target before the clipped term takes over);
    - on the update's first mini-batch, the gradient norms of the policy loss (surrogate) and of the
      weighted value loss, each on the encoder that actor and critic share, the actor's head (with
      its std) and the critic's head; and ``actor_clip_factor``, the factor rsl-rl's
      ``clip_grad_norm_(actor.parameters(), max_grad_norm)`` scales that group's summed gradient by
      (the value loss's gradient through the shared encoder counts in it); the same norms for the bounds
      loss of ``--bounds-loss-coef`` at coefficient 1 (``grad_*_bounds``, ``bounds_loss``): a coefficient C
      gives the actor's head C x ``grad_actor_head_bounds`` against the surrogate's ``grad_actor_head_policy``;
    - ``encoder_dead_units``: per activation layer of the encoder, on that mini-batch, how many units are
      <= 0 for every point of every sample, of how many, and the share of outputs <= 0 (dying ReLUs: what
      large gradient steps do to a network; an eager encoder only, as on the CPU). For ReLU that is
      "0 everywhere"; for ``--encoder-activation lrelu`` / ``elu`` it is "on the negative side
      everywhere", where such a unit still passes a small gradient (0.01 x, or exp(x)) and can recover;
    - the rollout's action means against the env's clip to [-1, 1] (``warp_afford.env``): ``mu_beyond_clip``,
      the share of mean components with |mu| > 1 over every valid transition, ``mu_beyond_clip_per_dim``
      (one share per action dimension), ``mu_abs_p95`` and ``action_std_mean``. A mean far beyond the clip
      drives its joint at full rate whatever the noise draws, so neither the deterministic policy nor the
      advantages can tell its samples apart there (they all clip to the same action)."""
    import torch

    from warp_afford.ppo import bounds_loss

    st = copy.deepcopy(storage)
    alg.normalize_value_targets(st)
    valid = torch.isfinite(st.advantages) if st.advantages is not None else torch.ones_like(st.returns, dtype=torch.bool)
    err = (st.returns - st.values)[valid].double()
    ret = st.returns[valid].double()
    out = dict(return_mean=float(ret.mean()), return_std=float(ret.std()), return_absmax=float(ret.abs().max()),
               value_rmse=float(err.pow(2).mean().sqrt()), beyond_clip=float((err.abs() > alg.clip_param).double().mean()),
               clip_param=float(alg.clip_param), value_normalized=alg.value_normalizer is not None)
    out.update(action_mean_saturation(st, valid))
    batch = next(iter(st.mini_batch_generator(alg.num_mini_batches, 1)))
    vn = alg.value_normalizer
    if vn is not None:
        vn.raw = True
    dead: dict = {}
    activations = (torch.nn.ReLU, torch.nn.LeakyReLU, torch.nn.ELU)  # train/run.py --encoder-activation

    def record(name):
        def hook(module, inputs, output):  # a unit is dead when it is <= 0 for every point of every sample
            o = output.detach().reshape(-1, output.shape[-1])
            dead[name] = [int((o <= 0).all(0).sum()), int(o.shape[-1]), float((o <= 0).double().mean())]
        return hook

    hooks = [m.register_forward_hook(record(f"{g}.{n}")) for g, e in alg.actor.cnns.items()
             for n, m in e.named_modules() if isinstance(m, activations)]
    try:
        alg.actor(batch.observations, stochastic_output=True)
        logp = alg.actor.get_output_log_prob(batch.actions)
        mu = alg.actor.output_mean  # [B, A], in the graph
        for h in hooks:
            h.remove()
        hooks = []
        values = alg.critic(batch.observations)
    finally:
        for h in hooks:
            h.remove()
        if vn is not None:
            vn.raw = False
    out["encoder_dead_units"] = dead  # {layer: [dead units, units, share of zero outputs]}; {} for a fused path
    adv = batch.advantages.squeeze(-1)
    keep = torch.isfinite(adv)
    ratio = torch.exp(logp - batch.old_actions_log_prob.squeeze(-1))
    surrogate = torch.max(-adv * ratio, -adv * ratio.clamp(1 - alg.clip_param, 1 + alg.clip_param))[keep].mean()
    value_loss = (values - batch.returns).pow(2).squeeze(-1)[keep].mean()  # = the clipped loss before any step
    bounds = bounds_loss(mu)[keep].mean()  # train/run.py --bounds-loss-coef's term, coef 1
    enc = [p for p in alg.actor.cnns.parameters() if p.requires_grad]
    enc_ids = {id(p) for p in enc}
    groups = dict(encoder=enc, actor_head=[p for p in alg.actor.parameters() if id(p) not in enc_ids and p.requires_grad],
                  critic_head=[p for p in alg.critic.parameters() if id(p) not in enc_ids and p.requires_grad])
    params = [p for g in groups.values() for p in g]
    grads = {}
    for name, loss in (("policy", surrogate), ("value", alg.value_loss_coef * value_loss), ("bounds", bounds)):
        g = torch.autograd.grad(loss, params, allow_unused=True, retain_graph=True) if loss.requires_grad else [None] * len(params)
        grads[name] = [torch.zeros_like(p) if x is None else x for p, x in zip(params, g)]
    i = 0
    for gname, ps in groups.items():
        for name in ("policy", "value", "bounds"):
            out[f"grad_{gname}_{name}"] = float(torch.sqrt(sum((x.double() ** 2).sum() for x in grads[name][i:i + len(ps)])))
        i += len(ps)
    n_actor = len(groups["encoder"]) + len(groups["actor_head"])
    total = float(torch.sqrt(sum(((a + b).double() ** 2).sum() for a, b in zip(grads["policy"][:n_actor], grads["value"][:n_actor]))))
    out["actor_clip_factor"] = min(1.0, alg.max_grad_norm / (total + 1e-6))
    out.update(surrogate=float(surrogate.detach()), value_loss=float(value_loss.detach()), bounds_loss=float(bounds.detach()))
    return out


def probe_checkpoint(path: str, device: str = "cpu", replicas: int = 2, warmup: int = 2, lrs=(1e-5, 1e-4, 3e-4),
                     value_coefs=(2.0, 0.0), seed: int = 0, num_objects: int | None = None,
                     value_norm: str | None = None) -> dict:
    """Run the probe on one checkpoint (see the module docstring); returns its figures. ``value_norm``
    (``"cumulative"`` or ``"popart"``): probe a run on raw returns as if resumed with ``--value-norm MODE``
    (its critic converted, outputs kept; the normaliser's statistics then hold the warm-up and probed
    rollouts' returns)."""
    import torch

    from warp_afford import resolve_device
    from warp_afford.runner import randomize_episode_phase
    from warp_afford.tasks import get_task

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from eval import build_policy_env, load_checkpoint, split_objects

    if replicas < 1:
        raise SystemExit(f"--replicas {replicas}: give at least 1 env per object")
    if warmup < 0:
        raise SystemExit(f"--warmup {warmup}: give 0 or more rollouts")
    device = resolve_device(device)
    ck, info = load_checkpoint(path, device)
    converted = bool(value_norm) and not info.get("value_norm")
    if converted:  # as train/run.py --resume ... --value-norm builds it; AffordPPO.load converts the critic
        cfg = copy.deepcopy(ck.get("train_cfg") or {})
        if "critic" not in cfg:
            raise SystemExit(f"--value-norm: {path} holds no train_cfg to convert")
        cfg["critic"]["value_normalization"] = value_norm
        ck, info = dict(ck, train_cfg=cfg), dict(info, value_norm=value_norm)
    task = get_task(info["task"])
    objs = split_objects(info, task.category, "train", path)
    if num_objects:
        objs = objs[:num_objects]
    env, runner, _ = build_policy_env(ck, info, objs, replicas, device, info.get("cloud_mode", "presampled"))
    alg = runner.alg
    alg.load(ck, {"actor": True, "critic": True, "optimizer": True}, strict=True)
    run_alg = (ck.get("train_cfg") or {}).get("algorithm", {})
    ck_lr = float(alg.step_learning_rate)  # the rate the run's optimiser stepped with (its --lr-min applied)
    plan = settings(ck_lr, list(lrs), list(value_coefs), float(run_alg.get("value_loss_coef", alg.value_loss_coef)))

    torch.manual_seed(seed)
    env.reset()
    randomize_episode_phase(env)
    orig_update = alg.update
    rows: list[dict] = []
    start: dict = {}
    calls = {"n": 0}

    def probing_update():
        calls["n"] += 1
        if calls["n"] <= warmup:  # warm-up rollouts: the policy acts, nothing is learned
            alg.storage.clear()
            return {}
        snap = dict(actor=copy.deepcopy(alg._raw_actor.state_dict()), critic=copy.deepcopy(alg._raw_critic.state_dict()),
                    optim=copy.deepcopy(alg.optimizer.state_dict()), storage=copy.deepcopy(alg.storage),
                    has_invalid=getattr(alg, "_has_invalid", False), schedule=alg.schedule, vc=alg.value_loss_coef,
                    per_update=alg._per_update)
        start.update(update_start(alg, snap["storage"]))
        print(f"[probe] {os.path.basename(os.path.dirname(path))}: start: " + ", ".join(
            f"{k} {v:.3g}" for k, v in start.items() if isinstance(v, float)), flush=True)
        for s in plan:
            alg._raw_actor.load_state_dict(snap["actor"])
            alg._raw_critic.load_state_dict(snap["critic"])
            alg.optimizer.load_state_dict(copy.deepcopy(snap["optim"]))  # it keeps the given tensors: Adam would step them
            alg.storage = copy.deepcopy(snap["storage"])
            alg._has_invalid = snap["has_invalid"]
            own = s["schedule"] == "adaptive"  # the run's own schedule (per mini-batch or per update)
            alg.schedule, alg._per_update = (snap["schedule"], snap["per_update"]) if own else ("fixed", False)
            alg.value_loss_coef = s["value_coef"]
            alg.set_step_learning_rate(s["lr"])
            torch.manual_seed(seed + 1)  # the same mini-batch order for every setting
            trace: list[tuple[float, float]] = []  # per optimiser step: the mini-batch's KL (adaptive only), the rate
            hook = alg.optimizer.register_step_pre_hook(lambda opt, a, k: trace.append(
                (float(alg._kls[-1]) if alg._kls else float("nan"), float(opt.param_groups[0]["lr"]))))
            try:
                out = orig_update()
            finally:
                hook.remove()
            row = dict(s, **distribution_kl(alg, snap["storage"]), lr_end=float(alg.step_learning_rate),
                       minibatch_kl=[t[0] for t in trace], minibatch_lr=[t[1] for t in trace])
            if "kl_start" in out:
                row["kl_start"] = out["kl_start"]
                row["kl_minibatch_mean"] = out["kl_mean"]
            row["value_loss"] = float(out.get("value", out.get("value_function", float("nan"))))
            rows.append(row)
            print(f"[probe] {os.path.basename(os.path.dirname(path))}: {s['name']}: KL {row['kl_mean']:.2e} "
                  f"(p95 {row['kl_p95']:.2e}), |dmu| {row['dmu_mean']:.3e}, lr at the end {row['lr_end']:.1e}", flush=True)
        alg._raw_actor.load_state_dict(snap["actor"])  # the checkpoint's weights again, as loaded
        alg._raw_critic.load_state_dict(snap["critic"])
        alg.optimizer.load_state_dict(copy.deepcopy(snap["optim"]))
        alg.schedule, alg.value_loss_coef, alg._per_update = snap["schedule"], snap["vc"], snap["per_update"]
        alg.set_step_learning_rate(ck_lr)
        alg.storage.clear()
        return {}

    alg.update = probing_update
    try:
        runner.learn(warmup + 1)
    finally:
        alg.update = orig_update
    return dict(checkpoint=os.path.abspath(path), iteration=int(ck.get("iter", -1)), run=info.get("variant"),
                seed=int(info.get("seed", 0)), device=str(device), num_envs=env.num_envs, objects=len(objs),
                warmup=warmup, checkpoint_lr=ck_lr, desired_kl=alg.desired_kl, value_norm_converted=converted,
                value_norm=info.get("value_norm") or None,
                start=start, rows=rows)


def markdown(results: list[dict]) -> str:
    lines = ["| checkpoint | iteration | setting | lr | value coef | KL mean | KL p95 | mean abs dmu | lr at end |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        name = os.path.basename(os.path.dirname(r["checkpoint"])) or r["checkpoint"]
        for row in r["rows"]:
            lines.append(f"| {name} | {r['iteration']} | {row['name']} | {row['lr']:.1e} | {row['value_coef']:g} | "
                         f"{row['kl_mean']:.2e} | {row['kl_p95']:.2e} | {row['dmu_mean']:.2e} | {row['lr_end']:.1e} |")
    lines += ["", "What each update starts from (value targets in the units the critic learns; gradient norms on the "
              "first mini-batch):", "",
              "| checkpoint | return mean | return std | value RMSE | share beyond clip | encoder grad policy / value | "
              "actor head policy / value | critic head value | actor clip factor |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        name = os.path.basename(os.path.dirname(r["checkpoint"])) or r["checkpoint"]
        st = r.get("start") or {}
        if st:
            lines.append(f"| {name} | {st['return_mean']:.3g} | {st['return_std']:.3g} | {st['value_rmse']:.3g} | "
                         f"{st['beyond_clip']:.2f} | {st['grad_encoder_policy']:.2e} / {st['grad_encoder_value']:.2e} | "
                         f"{st['grad_actor_head_policy']:.2e} / {st['grad_actor_head_value']:.2e} | "
                         f"{st['grad_critic_head_value']:.2e} | {st['actor_clip_factor']:.3g} |")
    sat = [r for r in results if "mu_beyond_clip" in (r.get("start") or {})]
    if sat:
        lines += ["", "Action means of the rollout against the env's clip to [-1, 1] (share of mean components "
                  "with |mu| > 1, overall and per action dimension; p95 of |mu|; mean action std):", "",
                  "| checkpoint | beyond clip | per dimension | p95 abs mu | action std | bounds loss (coef 1) | "
                  "actor head grad, bounds (coef 1) / policy |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in sat:
            name = os.path.basename(os.path.dirname(r["checkpoint"])) or r["checkpoint"]
            st = r["start"]
            dims = " ".join(f"{x:.2f}" for x in st["mu_beyond_clip_per_dim"])
            lines.append(f"| {name} | {st['mu_beyond_clip']:.3f} | {dims} | {st['mu_abs_p95']:.2f} | {st['action_std_mean']:.3f} | "
                         f"{st.get('bounds_loss', float('nan')):.3g} | {st.get('grad_actor_head_bounds', float('nan')):.2e} / "
                         f"{st.get('grad_actor_head_policy', float('nan')):.2e} |")
    layers = sorted({k for r in results for k in (r.get("start") or {}).get("encoder_dead_units", {})})
    if layers:
        lines += ["", "Encoder units that are <= 0 for every point of every sample of that mini-batch (dead / all; "
                  "share of outputs <= 0; for ReLU: 0):", "", "| checkpoint | " + " | ".join(layers) + " |",
                  "| --- |" + " --- |" * len(layers)]
        for r in results:
            name = os.path.basename(os.path.dirname(r["checkpoint"])) or r["checkpoint"]
            d = (r.get("start") or {}).get("encoder_dead_units", {})
            cells = [f"{d[k][0]} / {d[k][1]} ({d[k][2]:.2f})" if k in d else "-" for k in layers]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", nargs="+", required=True, help="checkpoints of train/run.py")
    p.add_argument("--device", default="cpu")
    p.add_argument("--replicas", type=int, default=2, help="envs per train object")
    p.add_argument("--num-objects", type=int, default=None, help="only the first N train objects")
    p.add_argument("--warmup", type=int, default=2, help="rollouts acted (no update) before the probed one")
    p.add_argument("--lrs", default="1e-5,1e-4,3e-4", help="fixed learning rates to try")
    p.add_argument("--value-coefs", default="2,0", help="value-loss coefficients to try at each fixed rate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--value-norm", nargs="?", const="popart", default=None, choices=("cumulative", "popart"),
                   help="probe runs on raw returns as if resumed with train/run.py --value-norm [MODE] (the critic "
                        "converted, its outputs kept; the statistics from the warm-up and probed rollouts)")
    p.add_argument("--out", default=None, help="directory for probe_kl.json and probe_kl.md")
    return p


def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    lrs = parse_floats(args.lrs, "--lrs")
    vcs = parse_floats(args.value_coefs, "--value-coefs")
    import warp as wp

    wp.config.quiet = True
    results = [probe_checkpoint(c, args.device, args.replicas, args.warmup, lrs, vcs, args.seed, args.num_objects,
                                args.value_norm) for c in args.checkpoint]
    md = markdown(results)
    print(md)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "probe_kl.json"), "w") as f:
            json.dump(results, f, indent=1)
        with open(os.path.join(args.out, "probe_kl.md"), "w") as f:
            f.write(md)
    return results


if __name__ == "__main__":
    main()
