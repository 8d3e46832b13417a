"""Evaluate checkpoints: ASR and MP on the train and test objects, mean +- std over seeds.

    python train/eval.py --checkpoint runs/pull_drawer_ours_s0/latest.pt [more.pt ...] [--device cuda]

For each checkpoint and split, every object gets ``--replicas`` envs that run ``--episodes``
episodes each with the deterministic policy (the mean action); an episode succeeds if the task's
criterion held at any step (an episode cut short by broken physics counts, with the success it
had reached by then). ASR = mean success over objects; MP = share of objects with success
>= 50 % (the paper's definitions). Checkpoints of the same task and variant (e.g. several seeds)
are aggregated to mean +- std. Writes ``results.md``, ``results.csv`` and ``per_object.csv`` (and,
with checkpoints of ``--baseline`` among them, ``comparison.md`` / ``.csv``: each other method's
difference of seed means and its permutation p-value) to
``--out``. The Contact Predictor of the checkpoint predicts the maps of the evaluated objects
(test objects were never in its contact buffers).

``--select-best`` follows the paper's protocol: each ``--checkpoint`` may be a run directory, whose
checkpoints (``model_<iteration>.pt``, every ``--select-every``-th) are evaluated on the train
objects; the one with the best train ASR is reported (its test split evaluated too), and
``selection.csv`` lists every candidate's train ASR. A run's candidates share one train-split env
(built once, put back into its built state before each candidate: the same reset draws as a fresh
build, tested), so the selection pays one env build per run, not one per candidate.

Clouds (``--cloud-mode``): ``raycast`` by default, i.e. true occlusion rendered every step (the
policy of a pre-sampled-cloud run then also meets the occlusion changes it never saw),
``presampled``, or ``train`` (whatever the run trained on). The mode is a column of the tables.
In ray-cast mode the affordance channel holds the CP's per-object scores of each object's
canonical cloud carried onto the observed points (``--raycast-scores canonical``), or the CP run
on each env's partial cloud every step (``per_step``); the default ``train`` takes the maps the
policy trained with (``canonical`` for a pre-sampled run, whose maps are the canonical ones).

``--actions sample`` draws each action from the policy's Gaussian, as in training, instead of taking
its mean (seeded by the run's seed): a policy whose stochastic success is far above its deterministic
ASR leans on its noise (session 33's pull_drawer runs, std still 1.0). The paper's protocol is the
default, ``mean``; the kind is a column of every table, and the two are neither pooled nor compared.
``--noise-scale S`` (with ``sample``) draws ``mean + S * (sample - mean)``: the same draws with the
noise scaled, from the mean (``S = 0``: exactly the mean action) to the training's (``S = 1``); the
column then reads ``sample x<S>``. Between a policy that scores 0 with its mean and 34 % sampled
(session 44's ours s7), a few scales tell how much noise its success needs.

``--set KEY=VALUE`` (repeatable) changes a task field or env option for the evaluation, e.g.
``--set success_fraction=0.75`` (an open task then needs 75 % of the joint range), on top of the
``--set`` the run trained with (``run.py --set``, kept in its run_info). The overrides in use are
the ``set`` column of every table; checkpoints evaluated with different ones are neither pooled
nor compared.

``--ablate map|mpo|both`` (affordance variants) shows the policy what a Contact Predictor that never
trained would show it: the run's own CP as initialised (rebuilt from the run's seed, as
``train/run.py`` built it) scores the objects in place of the checkpoint's, for the affordance
channel (``map``), the max-affordance point (``mpo``) or both. This is what a run whose CP gate never
opened observes, so it asks whether a trained policy uses what its trained CP shows it.
``--ablate map_shuffled`` is its control: the checkpoint's own scores of each object, moved to random
points of that object (the values the policy trained on, without their location; the MPO kept).
All but ``both`` need pre-sampled clouds (in ray-cast mode the MPO is taken from the observed map);
``both`` works with every cloud mode. The ablation is part of the ``maps`` column: an ablated evaluation is
neither pooled with an unablated one nor compared against it.
"""

from __future__ import annotations

import argparse
import copy
import functools
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def load_checkpoint(path: str, device: str = "cpu") -> tuple[dict, dict]:
    """(checkpoint, its run_info) of a warp-afford checkpoint file; a clear error otherwise."""
    import torch

    if os.path.isdir(path):
        raise SystemExit(f"{path} is a run directory: pass one of its checkpoints (e.g. {os.path.join(path, 'latest.pt')}), "
                         "or --select-best to choose among them")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ck = torch.load(path, weights_only=False, map_location=device)
    info = ck.get("run_info") if isinstance(ck, dict) else None
    if not isinstance(info, dict) or "task" not in info or "variant" not in info:
        raise SystemExit(f"{path}: no run_info with task and variant: not a checkpoint of train/run.py")
    return ck, info


EVAL_OWNED = {key: f"not an evaluation override (set by {by})" for key, by in {
    "cloud__mode": "--cloud-mode", "cloud__num_points": "the checkpoint (the policy's input size)",
    "contact_source": "the evaluation (no contacts are collected)", "objects": "--splits / --num-objects",
    "seed": "the checkpoint's seed", "num_envs": "--replicas x the objects", "device": "--device",
    "task": "the checkpoint"}.items()}
"""``--set`` keys the evaluation sets itself, and what sets them (:func:`warp_afford.cli.refuse_owned`)."""
ACTIONS = ("mean", "sample")
"""``--actions``: the policy's mean (deterministic, the paper's protocol) or samples of its Gaussian."""
ABLATIONS = {"map": "map: untrained CP", "mpo": "MPO: untrained CP", "both": "map and MPO: untrained CP",
             "map_shuffled": "map: trained scores shuffled over each object's points"}
"""``--ablate``: what the run's initial (untrained) Contact Predictor scores in place of the checkpoint's (or,
``map_shuffled``, the checkpoint's own scores moved to random points of the same object: the same values,
no location), and how the ``maps`` column says so."""


def actions_label(actions: str, noise_scale: float = 1.0) -> str:
    """The ``actions`` column: ``mean``, ``sample`` or, with the noise scaled, ``sample x<noise_scale>``."""
    if actions not in ACTIONS:
        raise ValueError(f"actions={actions!r}: use one of {', '.join(ACTIONS)}")
    if not (math.isfinite(noise_scale) and noise_scale >= 0.0):
        raise ValueError(f"noise_scale={noise_scale!r}: must be a finite number >= 0")
    if noise_scale != 1.0 and actions != "sample":
        raise ValueError(f"noise_scale={noise_scale:g} scales the noise of sampled actions: use it with "
                         f"--actions sample (got --actions {actions})")
    return actions if noise_scale == 1.0 else f"sample x{noise_scale:g}"


def run_overrides(info: dict, overrides: dict | None = None) -> dict:
    """The env of an evaluation: the run's own ``--set`` (``run_info["set"]``: it trained with them, and
    some change what the policy observes), then ``overrides`` (the evaluation's ``--set``) on top."""
    from warp_afford.cli import parse_set

    return {**parse_set(info.get("set") or []), **(overrides or {})}


def build_policy_env(ck: dict, info: dict, objs: list, replicas: int, device: str, cloud_mode: str,
                     raycast_scores: str = "train", overrides: dict | None = None, ablate: str | None = None):
    """(env, runner with the checkpoint's policy, maps) for ``objs`` x ``replicas`` envs: the env as the
    run observed it (points, extra observations such as the multitask one-hot over the run's object
    vocabulary), the checkpoint's Contact Predictor scoring these objects, frozen. ``maps``: the
    affordance maps the policy is shown (none, canonical, per_step). ``overrides``: task fields and env
    options of ``--set`` (e.g. ``success_fraction=0.75``; unknown ones are an error naming them), over
    the run's own (:func:`run_overrides`). ``ablate``: see :data:`ABLATIONS` (:func:`_ablate_maps`)."""
    env, runner, maps, _ = _build_policy_parts(ck, info, objs, replicas, device, cloud_mode, raycast_scores, overrides,
                                               ablate)
    return env, runner, maps


def _build_policy_parts(ck, info, objs, replicas, device, cloud_mode, raycast_scores="train", overrides=None,
                        ablate=None):
    """:func:`build_policy_env` and its (frozen) affordance loop: ``(env, runner, maps, loop)``."""
    import torch

    from warp_afford import make_env
    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop, trained_raycast_scores
    from warp_afford.models import default_train_cfg
    from warp_afford.runner import AffordRunner

    env = make_env(info["task"], len(objs) * replicas, device=device, seed=int(info.get("seed", 0)) + 1000,
                   objects=objs, cloud__num_points=int(info.get("num_points", 2048)), cloud__mode=cloud_mode,
                   contact_source="none", **run_overrides(info, overrides))
    if raycast_scores == "train":
        raycast_scores = trained_raycast_scores(info)
    acfg = AffordanceCfg(variant=info.get("variant", "ours"), cp_small=bool(info.get("cp_small", False)),
                         cp_precision=info.get("cp_precision", "fp32"), object_vocab=info.get("object_vocab"),
                         raycast_scores=raycast_scores)
    maps = "none" if not acfg.uses_affordance else raycast_scores if cloud_mode == "raycast" else "canonical"
    if ablate is not None:
        if ablate not in ABLATIONS:
            raise ValueError(f"ablate={ablate!r}: use one of {', '.join(ABLATIONS)}")
        if not acfg.uses_affordance:
            raise SystemExit(f"--ablate {ablate}: variant {acfg.variant!r} shows its policy no affordance to ablate")
        if ablate == "mpo" and not acfg.uses_mpo:
            raise SystemExit(f"--ablate mpo: variant {acfg.variant!r} has no MPO in its observation")
        if ablate != "both" and cloud_mode == "raycast":  # map_shuffled too: the ray-cast MPO follows the map
            raise SystemExit(f"--ablate {ablate}: ray-cast clouds take the MPO from the observed map, so the map and "
                             "the MPO cannot be ablated apart; use --cloud-mode presampled (or train, for a "
                             "pre-sampled run) or --ablate both")
        maps = f"{maps} ({ABLATIONS[ablate]})"
    torch.manual_seed(int(info.get("seed", 0)))  # as train/run.py before its loop: the CP's initial weights
    loop = AffordanceLoop(env, acfg)
    loop.initial_predictor_state = None if loop.predictor is None else copy.deepcopy(loop.predictor.state_dict())
    loop.ablate = ablate
    loop.seed = int(info.get("seed", 0))
    loop.freeze()
    cfg = copy.deepcopy(ck.get("train_cfg") or default_train_cfg())
    for part in ("actor", "critic"):  # eval batches are small and their sizes vary: eager encoder
        if isinstance(cfg.get(part, {}).get("pointnet_cfg"), dict):
            cfg[part]["pointnet_cfg"]["compile"] = False
    runner = AffordRunner(env, cfg, loop=None, log_dir=None, device=device, progress=False)
    _load_policy_weights(ck, loop, runner)
    return env, runner, maps, loop


def _load_policy_weights(ck: dict, loop, runner) -> None:
    """The checkpoint's Contact Predictor into ``loop`` (its scores and the env's maps refreshed; then
    ``loop.ablate``'s, :func:`_ablate_maps`) and its actor into ``runner``, in place (captured step
    graphs keep reading the same tensors)."""
    aff = ck.get("affordance") or {}
    if loop.predictor is not None and "predictor" in aff:
        loop.predictor.load_state_dict(aff["predictor"])
        loop._refresh_scores()
        loop._update_env_maps()
    if getattr(loop, "ablate", None):
        _ablate_maps(loop, loop.ablate)
    runner.alg.load(ck, {"actor": True}, strict=True)


def _ablate_maps(loop, ablate: str) -> None:
    """Show the policy the scores of the run's initial Contact Predictor (``loop.initial_predictor_state``)
    instead of the loaded one's: in the affordance channel (``map``), for the max-affordance point
    (``mpo``) or both (``both``: the initial weights are loaded, so every cloud mode sees them).
    ``map_shuffled``: the channel holds the loaded CP's scores of each object permuted over that
    object's points (one permutation per object, drawn from the run's seed), the MPO stays the loaded
    CP's: the values the policy trained on, without their location."""
    import torch

    env = loop.env
    if ablate == "map_shuffled":
        g = torch.Generator(device="cpu").manual_seed(int(loop.seed) + 4099)
        perm = torch.stack([torch.randperm(loop.scores.shape[1], generator=g) for _ in range(loop.scores.shape[0])])
        shuffled = torch.gather(loop.scores, 1, perm.to(loop.scores.device))
        env.affordance.copy_(shuffled[env.object_id])
        return
    if ablate == "both":
        loop.predictor.load_state_dict(loop.initial_predictor_state)
        loop._refresh_scores()
        loop._update_env_maps()
        return
    trained = {k: v.clone() for k, v in loop.predictor.state_dict().items()}
    scores_trained = loop.scores.clone()
    loop.predictor.load_state_dict(loop.initial_predictor_state)
    scores_initial = loop.trainer.predict(loop.points_obj0)
    loop.predictor.load_state_dict(trained)
    # _update_env_maps: the channel and the MPO's selection from loop.scores; then the channel replaced.
    loop.scores.copy_(scores_trained if ablate == "map" else scores_initial)
    loop._update_env_maps()
    env.affordance.copy_((scores_initial if ablate == "map" else scores_trained)[env.object_id])


def policy_env(ck: dict, info: dict, objs: list, replicas: int, device: str, cloud_mode: str,
               raycast_scores: str = "train", overrides: dict | None = None, cache: dict | None = None,
               ablate: str | None = None):
    """:func:`build_policy_env`, reusing the env of the previous call through ``cache`` (a dict the
    caller keeps, e.g. over one run's ``--select-best`` candidates) when everything but the weights is
    the same (run_info, actor config, objects, replicas, clouds, maps, ``--set``): the env is put back
    into the state it was built in (:meth:`~warp_afford.env.AffordEnv.load_state_dict` of a snapshot
    taken then: simulation, episode buffers and RNG, so the resets draw the same), then this
    checkpoint's CP and actor are loaded in place. Without a cache, or on a miss, a fresh build (the
    cache then holds it instead of the previous one)."""
    import json

    key = None
    if cache is not None:
        has_cp = "predictor" in (ck.get("affordance") or {})
        key = json.dumps([info, (ck.get("train_cfg") or {}).get("actor"), [o.name for o in objs], replicas, device,
                          cloud_mode, raycast_scores, sorted((overrides or {}).items()), has_cp, ablate],
                         sort_keys=True, default=str)
        if cache.get("key") == key:
            env, runner, maps, loop = cache["parts"]
            env.load_state_dict(cache["snapshot"])
            _load_policy_weights(ck, loop, runner)
            cache["hits"] = cache.get("hits", 0) + 1
            return env, runner, maps
        cache.clear()
    env, runner, maps, loop = _build_policy_parts(ck, info, objs, replicas, device, cloud_mode, raycast_scores,
                                                  overrides, ablate)
    if cache is not None:
        cache.update(key=key, parts=(env, runner, maps, loop), snapshot=env.state_dict())
    return env, runner, maps


def evaluate_checkpoint(path: str, split: str, device: str | None, episodes: int, replicas: int,
                        num_objects: int | None = None, cloud_mode: str = "raycast", raycast_scores: str = "train",
                        overrides: dict | None = None, actions: str = "mean", cache: dict | None = None,
                        ablate: str | None = None, noise_scale: float = 1.0):
    """Per-object episode table (``metrics.ObjectSuccess`` rows) of one checkpoint on one split
    (``overrides``: ``--set`` task fields / env options, recorded as ``info["eval_set"]``; ``actions``:
    ``"mean"``, the deterministic policy of the paper's protocol, or ``"sample"``, actions drawn from
    the policy's Gaussian as in training, seeded by the run's seed: ``info["eval_actions"]``; ``cache``:
    reuse the previous call's env, :func:`policy_env`; ``ablate``: :data:`ABLATIONS`, in ``info["eval_maps"]``;
    ``noise_scale``: with ``"sample"``, the draws' distance from the mean scaled by it, :func:`actions_label`)."""
    import torch

    from warp_afford import resolve_device
    from warp_afford.cli import format_set, refuse_owned
    from warp_afford.metrics import episode_success_table
    from warp_afford.tasks import get_task

    label = actions_label(actions, noise_scale)
    overrides = dict(overrides or {})
    refuse_owned(overrides, EVAL_OWNED)
    device = resolve_device(device)
    ck, info = load_checkpoint(path, device)
    used = run_overrides(info, overrides)  # the run's --set and this evaluation's: the 'set' column
    task = get_task(info["task"])
    objs = split_objects(info, task.category, split, path)
    if num_objects:
        objs = objs[:num_objects]
    if cloud_mode == "train":
        cloud_mode = info.get("cloud_mode", "presampled")
    if not objs:
        print(f"[eval] {path}: no {split} objects to evaluate: split skipped", flush=True)
        return [], dict(info, eval_cloud_mode=cloud_mode, eval_maps="", eval_set=format_set(used),
                        eval_actions=label, iteration=int(ck.get("iter", -1)))
    env, runner, maps = policy_env(ck, info, objs, replicas, device, cloud_mode, raycast_scores, overrides, cache,
                                   ablate)
    info = dict(info, eval_cloud_mode=cloud_mode, eval_maps=maps, eval_set=format_set(used),
                eval_actions=label, iteration=int(ck.get("iter", -1)), object_families=object_families(objs))
    policy = runner.get_inference_policy(device)
    if actions == "sample":  # the training's stochastic policy (the env clips to [-1, 1] as in training)
        torch.manual_seed(int(info.get("seed", 0)) + 2000)
        actor = policy
        if noise_scale == 1.0:
            policy = lambda obs: actor(obs, stochastic_output=True)  # noqa: E731
        else:
            def policy(obs):  # the draw, then its distance from the mean (kept by the distribution) scaled
                sample = actor(obs, stochastic_output=True)
                mean = actor.distribution.mean
                return mean + noise_scale * (sample - mean)
    env.reset()
    obs = env.get_observations()
    ids, succ = [], []
    done_count = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)
    with torch.inference_mode():
        while bool((done_count < episodes).any()):
            obs, _, dones, extras = env.step(policy(obs))
            d = dones.bool() & (done_count < episodes)
            if bool(d.any()):
                ids += [objs[i].name for i in env.object_id[d].tolist()]
                succ += extras["success"][d].tolist()
            done_count += dones.long()
    return episode_success_table(ids, succ, split=split), info


def object_families(objs) -> dict:
    """``{object name: family}``: the object's variant (e.g. ``drawer_with_door``), else its category."""
    return {o.name: o.family for o in objs}


@functools.lru_cache(maxsize=None)
def shipped_families(task: str) -> dict:
    """``{object name: family}`` of the shipped objects of the task's category (both splits): the
    families of tables written before ``per_object.csv`` had a family column ({} for a task without
    shipped objects here: no families table)."""
    from warp_afford.assets import shipped_split
    from warp_afford.tasks import get_task

    out: dict = {}
    try:
        cat = get_task(task).category
        for sp in ("train", "test"):
            out.update(object_families(shipped_split(cat, sp)))
    except (KeyError, ValueError, OSError):
        return {}
    return out


def split_objects(info: dict, category: str, split: str, path: str = "checkpoint") -> list:
    """The objects of ``split`` for the run of ``info`` (its ``run_info``).

    'train': the objects the run trained on (``run_info["run_objects"]``, every process's, in order),
    loaded from the run's ``--objects`` when it had them (``objects_source``), else from the shipped
    train split: a run on a subset (``--num-objects``, the small CPU default) is evaluated on that
    subset, and the multitask oracle (trained on train and test objects) on the train ones.
    Checkpoints from before that record are evaluated on the whole shipped train split, with a
    warning. 'test': the shipped test split of ``category`` (multitask: those of its objects that the
    run's one-hot codes).
    """
    from warp_afford.assets import load_objects, shipped_split

    if split == "test":
        objs = shipped_split(category, "test")
        vocab = info.get("object_vocab")
        if vocab is not None:  # multitask: the one-hot has codes for the run's objects only
            kept = [o for o in objs if o.name in set(vocab)]
            if len(kept) < len(objs):
                print(f"[eval] {path}: multitask trained on {len(kept)} of the {len(objs)} test objects; "
                      "evaluating those (the one-hot has no code for the others)", flush=True)
            objs = kept  # may be empty: the split is then skipped
        return objs
    if split != "train":
        raise SystemExit(f"Unknown split {split!r}: use train or test")
    source = info.get("objects_source")
    objs = load_objects(source, category=category) if source else shipped_split(category, "train")
    # recorded since session 14; older checkpoints: the multitask vocabulary, or one process's objects
    trained = info.get("run_objects") or info.get("object_vocab") or (
        info.get("objects") if int(info.get("world_size", 1)) == 1 else None)
    if trained is None:
        print(f"[eval] warning: {path} does not record the objects it trained on (older checkpoint): "
              f"evaluating all {len(objs)} shipped train objects as its train split", flush=True)
        return objs
    names = set(trained)
    kept = [o for o in objs if o.name in names]
    if not kept:
        raise SystemExit(f"{path}: none of the {len(trained)} objects it trained on ({', '.join(trained[:3])}, ...) "
                         f"is among the {'--objects of the run' if source else 'shipped train objects'}")
    return kept


def run_candidates(path: str, every: int = 1) -> list:
    """Checkpoints of one run to choose from (``--select-best``): a directory's ``model_<iteration>.pt``
    in iteration order, every ``every``-th of them and always the last (plus ``latest.pt`` when it is
    newer than all of them); a file is its own only candidate."""
    import glob
    import re

    if os.path.isfile(path):
        return [path]
    if not os.path.isdir(path):
        raise FileNotFoundError(f"checkpoint or run directory not found: {path}")
    found = []
    for f in glob.glob(os.path.join(path, "model_*.pt")):
        m = re.fullmatch(r"model_(\d+)\.pt", os.path.basename(f))
        if m:
            found.append((int(m.group(1)), f))
    found.sort()
    picked = [f for i, (_, f) in enumerate(found) if i % max(1, every) == 0 or i == len(found) - 1]
    latest = os.path.join(path, "latest.pt")
    if os.path.isfile(latest):
        import torch

        it = int(torch.load(latest, weights_only=False, map_location="cpu").get("iter", -1))
        if not found or it > found[-1][0]:
            picked.append(latest)
    if not picked:
        raise FileNotFoundError(f"{path}: no model_<iteration>.pt or latest.pt checkpoints in this run directory")
    return picked


def pick_best(scores: list) -> int:
    """Index of the best of ``[(iteration, train ASR), ...]``: highest train ASR, the later
    iteration on a tie (the paper keeps the checkpoint with the best train ASR)."""
    if not scores:
        raise ValueError("pick_best: no candidates")
    return max(range(len(scores)), key=lambda i: (scores[i][1], scores[i][0]))


def read_per_object_tables(paths) -> dict:
    """``{checkpoint: (ObjectSuccess rows, info)}`` from ``per_object.csv`` files written by this
    command (columns object, split, episodes, successes, checkpoint, clouds, task, variant; maps, set,
    actions and seed where present: tables from before those columns leave them empty, or ``mean``
    for actions, the only kind there was)."""
    import csv

    from warp_afford.metrics import ObjectSuccess

    out: dict = {}
    need = {"object", "split", "episodes", "successes", "checkpoint", "clouds", "task", "variant"}
    for path in paths:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            missing = need - set(reader.fieldnames or [])
            if missing:
                raise SystemExit(f"{path}: not a per_object.csv of train/eval.py (missing columns {sorted(missing)})")
            for r in reader:
                table, info = out.setdefault(r["checkpoint"], ([], {"task": r["task"], "variant": r["variant"],
                                                                   "eval_cloud_mode": r["clouds"],
                                                                   "eval_maps": r.get("maps") or "",
                                                                   "eval_set": r.get("set") or "",
                                                                   "eval_actions": r.get("actions") or "mean",
                                                                   "seed": r.get("seed") or None}))
                if ((info["task"], info["variant"], info["eval_cloud_mode"], info["eval_set"], info["eval_actions"],
                     info["eval_maps"]) != (r["task"], r["variant"], r["clouds"], r.get("set") or "",
                                            r.get("actions") or "mean", r.get("maps") or "")):
                    raise SystemExit(f"{path}: checkpoint {r['checkpoint']} appears with different "
                                     "task/variant/clouds/set/actions/maps")
                if any(x.object_id == r["object"] and x.split == r["split"] for x in table):
                    raise SystemExit(f"{path}: object {r['object']} ({r['split']}) of {r['checkpoint']} appears twice "
                                     "(the same evaluation given twice?)")
                table.append(ObjectSuccess(r["object"], r["split"], int(r["episodes"]), int(r["successes"])))
                fam = r.get("family") or shipped_families(r["task"]).get(r["object"], "")  # older tables: shipped
                info.setdefault("object_families", {})[r["object"]] = fam
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", nargs="+")
    src.add_argument("--from-tables", nargs="+", metavar="PER_OBJECT_CSV",
                     help="no envs: rebuild the results and the comparison from the per_object.csv of earlier "
                          "evaluations (e.g. ours and rl evaluated in separate processes)")
    p.add_argument("--device", default=None)
    p.add_argument("--episodes", type=int, default=16, help="episodes per env")
    p.add_argument("--replicas", type=int, default=1, help="envs per object")
    p.add_argument("--num-objects", type=int, default=None, help="evaluate only the first N objects of each split")
    p.add_argument("--splits", nargs="+", default=["train", "test"])
    p.add_argument("--cloud-mode", default="raycast", choices=["raycast", "presampled", "train"],
                   help="point clouds during evaluation (default raycast: true occlusion every step)")
    p.add_argument("--raycast-scores", default="train", choices=["train", "canonical", "per_step"],
                   help="ray-cast clouds: the CP's per-object canonical scores carried onto the observed points, "
                        "or the CP run on every env's partial cloud every step; default: the maps the run trained with")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="task field or env option for the evaluation, repeatable (e.g. success_fraction=0.75 for a "
                        "stricter success test, episode_length=96); a column of the tables: checkpoints evaluated "
                        "with different --set are neither pooled nor compared")
    p.add_argument("--actions", default="mean", choices=list(ACTIONS),
                   help="mean: the deterministic policy (the paper's protocol, default); sample: actions drawn from "
                        "the policy's Gaussian as in training (seeded by the run's seed), to see how much a policy "
                        "leans on its noise; a column of the tables: the two are neither pooled nor compared")
    p.add_argument("--noise-scale", type=float, default=1.0,
                   help="with --actions sample: draw mean + S * (sample - mean), the noise scaled by S (0: the mean "
                        "action, 1: the training's, default); the actions column reads 'sample xS'")
    p.add_argument("--ablate", default=None, choices=list(ABLATIONS),
                   help="show the policy the run's untrained (initial) Contact Predictor's scores instead of the "
                        "checkpoint's: in the affordance channel (map), for the MPO (mpo) or both; what a run whose "
                        "CP gate never opened sees. map_shuffled: the checkpoint's scores moved to random points of "
                        "the same object (its values without their location). Part of the maps column (all but "
                        "both need pre-sampled clouds)")
    p.add_argument("--baseline", default="rl",
                   help="method the others are compared with (difference of seed means, permutation p-value): "
                        "comparison.md / .csv when its checkpoints are among the given ones")
    p.add_argument("--select-best", action="store_true",
                   help="each --checkpoint may be a run directory: evaluate its checkpoints on the train objects "
                        "and report the one with the best train ASR (the paper's protocol; selection.csv lists them)")
    p.add_argument("--select-every", type=int, default=1,
                   help="--select-best: consider every N-th checkpoint of a run directory (and always its last)")
    p.add_argument("--out", default="runs/eval")
    p.add_argument("--verbose", action="store_true", help="keep Warp's module-load messages")
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    import warp as wp

    wp.config.quiet = not args.verbose
    for name in ("episodes", "replicas", "num_objects", "select_every"):
        v = getattr(args, name)
        if v is not None and v < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {v}")
    bad = [sp for sp in args.splits if sp not in ("train", "test")]
    if bad:
        parser.error(f"--splits: unknown split {bad[0]!r}; use train and/or test")
    if args.select_best and "train" not in args.splits:
        raise SystemExit("--select-best chooses on the train ASR: keep 'train' in --splits")
    from warp_afford.cli import parse_set

    overrides = parse_set(args.overrides, EVAL_OWNED)
    if overrides and args.from_tables:
        parser.error("--set applies to evaluations; --from-tables reads tables whose 'set' column says how they were run")
    if args.ablate and args.from_tables:
        parser.error("--ablate applies to evaluations; --from-tables reads tables whose 'maps' column says how they were run")
    try:
        actions_label(args.actions, args.noise_scale)
    except ValueError as e:
        parser.error(f"--noise-scale: {e}")

    from warp_afford.metrics import (compare_methods, family_rows, object_rows, seed_metrics, summary_rows,
                                     write_csv_table, write_markdown_table)

    results: dict = {}
    per_object = []
    families: dict = {}  # object name -> family, from every evaluated split (or table) so far
    groups: dict = {}  # (task, variant) -> how its checkpoints were evaluated, and which runs they are

    def add(ck, table, info):
        key = (info["task"], info["variant"])
        how = (info["eval_cloud_mode"], info.get("eval_maps", ""), info.get("eval_set", ""),
               info.get("eval_actions", "mean"))
        g = groups.setdefault(key, {"how": how, "checkpoints": [], "seeds": {}})
        if g["how"] != how:
            raise SystemExit(f"{key[0]}/{key[1]}: checkpoints evaluated with different clouds/maps/set/actions ({g['how']} vs "
                             f"{how} for {ck}): their seeds cannot be pooled; evaluate them in separate calls")
        if ck in g["checkpoints"]:
            raise SystemExit(f"{ck} is given twice: each checkpoint counts as one seed")
        seed = info.get("seed")
        if seed not in (None, "") and str(seed) in g["seeds"]:
            raise SystemExit(f"{ck} and {g['seeds'][str(seed)]} are both {key[0]}/{key[1]} seed {seed}: "
                             "seeds must be independent runs (use --select-best to choose among one run's checkpoints)")
        g["checkpoints"].append(ck)
        if seed not in (None, ""):
            g["seeds"][str(seed)] = ck
        m = seed_metrics(table)
        print(f"{ck}: " + ", ".join(f"{k}={v:.3f}" for k, v in m.items() if not k.endswith("objects")), flush=True)
        results.setdefault(info["task"], {}).setdefault(info["variant"], []).append(m)
        families.update(info.get("object_families") or {})  # --from-tables' rows carry theirs
        per_object.extend(dict(r, checkpoint=ck, clouds=how[0], maps=how[1], set=how[2], actions=how[3], task=info["task"],
                               variant=info["variant"], seed="" if seed is None else seed,
                               family=families.get(r["object"], "")) for r in object_rows(table))

    if args.from_tables:
        for ck, (table, info) in read_per_object_tables(args.from_tables).items():
            add(ck, table, info)
        args.splits = [s for s in args.splits if any(f"{s}_asr" in m for v in results.values()
                                                      for seeds in v.values() for m in seeds)]
    def evaluate(ck, splits, required=True, cache=None):
        table, info = [], {}
        for split in splits:
            rows, split_info = evaluate_checkpoint(ck, split, args.device, args.episodes, args.replicas,
                                                   args.num_objects, cloud_mode=args.cloud_mode,
                                                   raycast_scores=args.raycast_scores, overrides=overrides,
                                                   actions=args.actions, cache=cache, ablate=args.ablate,
                                                   noise_scale=args.noise_scale)
            families.update(split_info.get("object_families") or {})
            if rows or not info:  # a skipped (empty) split does not say how the others were evaluated
                info = split_info
            table += rows
        if not table and required:
            raise SystemExit(f"{ck}: nothing to evaluate on the splits {', '.join(splits)}")
        return table, info

    selection = []
    for ck in args.checkpoint or []:
        if not args.select_best:
            add(ck, *evaluate(ck, args.splits))
            continue
        cands = []
        cache: dict = {}  # the candidates of one run share one train-split env (policy_env)
        for c in run_candidates(ck, args.select_every):
            table, info = evaluate(c, ["train"], cache=cache)
            cands.append((c, info["iteration"], seed_metrics(table)["train_asr"], table, info))
        cache.clear()
        best = pick_best([(it, asr) for _, it, asr, _, _ in cands])
        for i, (c, it, asr, _, _) in enumerate(cands):
            selection.append(dict(run=ck, checkpoint=c, iteration=it, train_asr=asr, chosen=int(i == best)))
        c, _, _, table, info = cands[best]
        rest = [sp for sp in args.splits if sp != "train"]
        if rest:
            more, more_info = evaluate(c, rest, required=False)
            if more:
                table, info = table + more, more_info
        add(c, table, info)
    metrics = [f"{s}_{m}" for m in ("asr", "mp") for s in args.splits]
    rows = [dict(r, **dict(zip(("clouds", "maps", "set", "actions"), groups[(r["task"], r["method"])]["how"])))
            for r in summary_rows(results, metrics=metrics)]
    os.makedirs(args.out, exist_ok=True)
    md = write_markdown_table(os.path.join(args.out, "results.md"), rows)
    write_csv_table(os.path.join(args.out, "results.csv"), rows)
    write_csv_table(os.path.join(args.out, "per_object.csv"), per_object)
    if selection:
        write_csv_table(os.path.join(args.out, "selection.csv"), selection)
    print(md)
    fam_rows = family_rows(per_object, splits=args.splits)
    if fam_rows:  # ASR per object family (tasks whose objects span several), e.g. drawer / drawer_with_door
        print(write_markdown_table(os.path.join(args.out, "families.md"), fam_rows, title="ASR per object family"))
        write_csv_table(os.path.join(args.out, "families.csv"), fam_rows)
    print(f"[eval] wrote results.md, results.csv and per_object.csv to {os.path.abspath(args.out)}", flush=True)
    comparable = {}  # a method is compared with the baseline only on the same clouds, --set and actions
    for task, methods in results.items():
        if args.baseline not in methods:
            continue
        base = groups[(task, args.baseline)]["how"]
        same = lambda v: tuple(groups[(task, v)]["how"][i] for i in (0, 2, 3)) == (base[0], base[2], base[3])  # noqa: E731
        comparable[task] = {v: m for v, m in methods.items() if same(v)}
        for v in sorted(set(methods) - set(comparable[task])):
            how = groups[(task, v)]["how"]
            print(f"[eval] {task}/{v} is not compared with {args.baseline}: evaluated on {how[0]} clouds with "
                  f"--set {how[2] or '(none)'} and {how[3]} actions, {args.baseline} on {base[0]} with --set "
                  f"{base[2] or '(none)'} and {base[3]} actions", flush=True)
    comps = compare_methods(comparable, baseline=args.baseline, metrics=metrics)
    if comps:
        write_csv_table(os.path.join(args.out, "comparison.csv"), comps)
        # percent points for the difference; the p-value as it is
        cmp_md = write_markdown_table(os.path.join(args.out, "comparison.md"),
                                      [dict(r, p_value=f"{r['p_value']:.3f}") for r in comps],
                                      title=f"Against {args.baseline} (two-sided permutation test over seeds)")
        print(cmp_md)
    return rows


if __name__ == "__main__":
    from warp_afford.cli import run_cli

    run_cli(main)
