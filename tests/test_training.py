"""End-to-end learning on CPU: tiny runs, checkpoints, exact resume, every variant."""

from __future__ import annotations

import copy
import glob
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "train"))


def args_for(tmp_path, *extra):
    import run

    return run.build_parser().parse_args([
        "--device", "cpu", "--num-objects", "2", "--replicas", "1", "--steps-per-env", "4", "--num-points", "128",
        "--no-progress", "--log-dir", str(tmp_path), "--checkpoint-every", "1", *extra,
    ])


def make_runner(tmp_path, *extra):
    import run

    from warp_afford.runner import AffordRunner

    args = args_for(tmp_path, *extra)
    env, loop, cfg, info = run.build(args)
    loop.cfg.success_gate = -1.0  # train the CP from the first iteration (the gate is tested elsewhere)
    if loop.trainer is not None:
        loop.trainer.success_gate = -1.0
        loop.trainer.rounds = 1
        loop.success_rate.fill_(0.5)  # no episode ends within these tiny runs: give every object weight
    runner = AffordRunner(env, cfg, loop=loop, log_dir=str(tmp_path), device="cpu", checkpoint_every=1,
                          run_info=info, progress=False)
    return runner


def params(runner):
    out = {f"actor.{k}": v.clone() for k, v in runner.alg.get_policy().state_dict().items()}
    if runner.loop.predictor is not None:
        out.update({f"cp.{k}": v.clone() for k, v in runner.loop.predictor.state_dict().items()})
    return out


def collect_rollout(runner, steps: int = 4, returns: bool = True):
    """One rollout of ``steps`` steps into the runner's PPO storage, and (``returns``) its returns (no
    update); the last observation."""
    alg = runner.alg
    obs = runner.env.get_observations()
    with torch.inference_mode():
        for _ in range(steps):
            obs, rew, dones, extras = runner.env.step(alg.act(obs))
            alg.process_env_step(obs, rew, dones, extras)
        if returns:
            alg.compute_returns(obs)
    return obs


def recorded_update(alg):
    """``alg.update()`` with every mini-batch it drew recorded: (its output, [(values, returns, value
    normaliser's raw flag) per mini-batch])."""
    st, batches = alg.storage, []
    plain = st.mini_batch_generator

    def recording(*a, **k):
        for b in plain(*a, **k):
            batches.append((b.values.clone(), b.returns.clone(), getattr(alg.value_normalizer, "raw", None)))
            yield b

    st.mini_batch_generator = recording
    try:
        out = alg.update()
    finally:
        del st.mini_batch_generator
    return out, batches


@pytest.mark.parametrize("task,mode", [("pull_drawer", "presampled"), ("open_door", "raycast")])
def test_checkpoint_resume_reproduces_uninterrupted_run(tmp_path, task, mode):
    """(ray-cast clouds: a resumed run's first observation repeats the sampling of the uninterrupted
    run's, which took it before the checkpoint was written)"""
    torch.manual_seed(0)
    a = make_runner(tmp_path / "a", "--task", task, "--cloud-mode", mode)
    a.learn(2)
    assert os.path.isfile(tmp_path / "a" / "model_2.pt") and os.path.isfile(tmp_path / "a" / "latest.pt")
    ck = torch.load(tmp_path / "a" / "model_1.pt", weights_only=False)
    for key in ("actor_state_dict", "optimizer_state_dict", "affordance", "env", "rng", "iter"):
        assert key in ck
    assert "predictor" in ck["affordance"] and "buffer" in ck["affordance"]
    full = params(a)
    buf_full = a.loop.buffer.state_dict()

    # A fresh process-equivalent: new env and runner, resumed from the iteration-1 checkpoint.
    b = make_runner(tmp_path / "b", "--task", task, "--cloud-mode", mode)
    b.load(str(tmp_path / "a" / "model_1.pt"))
    assert b.completed_iterations == 1
    b.learn(1)
    resumed = params(b)
    assert full.keys() == resumed.keys()
    for k in full:
        torch.testing.assert_close(resumed[k], full[k], rtol=0, atol=0, msg=k)
    buf_res = b.loop.buffer.state_dict()
    torch.testing.assert_close(buf_res["counts"], buf_full["counts"])
    torch.testing.assert_close(buf_res["positions"], buf_full["positions"], rtol=0, atol=0)


@pytest.mark.parametrize("variant", ["ours", "rl", "no_mpo", "no_mpr", "multitask"])
def test_every_variant_runs_one_iteration(tmp_path, variant):
    r = make_runner(tmp_path, "--task", "close_door", "--variant", variant)
    obs = r.env.get_observations()
    base_dim = 11 * 3 + 3 + 4
    extra = {"ours": 3, "rl": 0, "no_mpo": 0, "no_mpr": 3, "multitask": 2}[variant]
    assert obs["policy"].shape[1] == base_dim + extra
    assert r.loop.buffer.capacity == 512 and r.run_info["buffer_capacity"] == 512
    sl = r.env.policy_obs_slices()
    assert max(v.stop for v in sl.values()) == obs["policy"].shape[1] and ("mpo" in sl) == (extra == 3)
    if "mpo" in sl:
        torch.testing.assert_close(obs["policy"][:, sl["mpo"]], r.env.mpo_robot)
    torch.testing.assert_close(obs["policy"][:, sl["prev_actions"]], r.env.prev_actions)
    assert (r.env.extra_reward is not None) == (variant in ("ours", "no_mpo"))
    r.learn(1)
    assert r.completed_iterations == 1
    if variant in ("rl", "multitask"):
        assert torch.all(r.env.affordance == 0) and r.loop.predictor is None
    else:
        assert "Affordance/cp_loss" in r.last_stats


def test_same_seed_same_initial_networks(tmp_path):
    """--seed fixes the Contact Predictor's initial weights (fresh runs reproduce; it was built unseeded)."""
    import run

    nets = []
    for seed in (3, 3, 4):
        env, loop, cfg, info = run.build(args_for(tmp_path, "--task", "close_door", "--seed", str(seed)))
        nets.append({k: v.clone() for k, v in loop.predictor.state_dict().items()})
        torch.manual_seed(123)  # whatever ran in between: build() seeds what it builds
    assert all(torch.equal(nets[0][k], nets[1][k]) for k in nets[0])
    assert loop.buffer.capacity == 512
    env, loop, cfg, info = run.build(args_for(tmp_path, "--task", "close_door", "--buffer-capacity", "64"))
    assert loop.buffer.capacity == 64 and info["buffer_capacity"] == 64
    assert not all(torch.equal(nets[0][k], nets[2][k]) for k in nets[0])


def test_observed_mpo_follows_the_reset_pose(tmp_path, monkeypatch):
    """The MPO in the observation of a reset env is computed from the reset poses, not from the
    pre-reset ones that the step's MPR used."""
    import dataclasses

    from warp_afford.tasks import TASKS

    monkeypatch.setitem(TASKS, "close_door", dataclasses.replace(TASKS["close_door"], episode_length=2))
    r = make_runner(tmp_path, "--task", "close_door", "--variant", "ours")
    env, loop = r.env, r.loop
    loop.scores.copy_(env.clouds.object_part_mask.float())  # the max-affordance points lie on the door
    loop._update_env_maps()
    zeros = torch.zeros(env.num_envs, env.num_actions)
    env.reset()
    env.step(zeros)
    env._q[:, env.scene.part_dof_local] = 1.2  # swung far open; the next step times out and resets to 0.3 rad
    obs, _, dones, _ = env.step(zeros)
    assert dones.all()
    observed = obs["policy"][:, env.policy_obs_slices()["mpo"]].clone()
    loop._update_mpo()  # from the current (reset) poses
    torch.testing.assert_close(observed, env.mpo_robot)


def test_two_stage_needs_a_pretrained_policy(tmp_path):
    import run

    with pytest.raises(SystemExit, match="needs --pretrained"):
        run.main(["--device", "cpu", "--variant", "two_stage", "--num-objects", "2", "--replicas", "1",
                  "--max-iterations", "1", "--log-dir", str(tmp_path), "--no-progress"])


@pytest.fixture(scope="module")
def rl_checkpoint(tmp_path_factory):
    """A 'rl' close_door policy after one iteration (the two-stage variant's pretrained policy)."""
    d = tmp_path_factory.mktemp("rl")
    rl = make_runner(d, "--task", "close_door", "--variant", "rl")
    rl.learn(1)
    return str(d / "latest.pt")


TWO_STAGE = ["--device", "cpu", "--task", "close_door", "--variant", "two_stage", "--num-objects", "2",
             "--replicas", "1", "--steps-per-env", "4", "--num-points", "128", "--no-progress"]


def test_two_stage_trains_cp_on_pretrained_contacts_then_fine_tunes_the_pretrained_policy(tmp_path, monkeypatch,
                                                                                          rl_checkpoint):
    """Stage 1 trains the CP on the fixed policy's episodes (success counted over all of them), then
    freezes it; stage 2 starts from the pretrained actor and critic with zero weight on the MPO."""
    import dataclasses

    import run

    from warp_afford.tasks import TASKS

    # 4-step episodes that all succeed (closed enough at any opening): each stage-1 iteration ends one
    # episode per env, and the CP gate passes at once.
    monkeypatch.setitem(TASKS, "close_door", dataclasses.replace(TASKS["close_door"], success_threshold=10.0,
                                                                 episode_length=4))
    seen_affordance = []
    stage1_obs = run._stage1_obs
    monkeypatch.setattr(run, "_stage1_obs", lambda o: seen_affordance.append(o["points"][..., 4].abs().max())
                        or stage1_obs(o))
    runner = run.main(TWO_STAGE + ["--pretrained", rl_checkpoint, "--stage1-iterations", "3",
                                   "--max-iterations", "0", "--log-dir", str(tmp_path / "ts")])
    loop = runner.loop
    assert loop.frozen and loop.num_cp_updates == 3 and len(loop.trainer.optimizer.state) > 0
    torch.testing.assert_close(loop.success_rate, torch.ones(2))  # the mean over every stage-1 episode
    assert len(seen_affordance) == 12 and max(seen_affordance) > 0  # maps were live, and zeroed for the policy
    assert not runner.env.use_mpo or "mpo" in runner.env.policy_obs_slices()
    # stage 2 starts from the pretrained policy: every weight copied, the 3 MPO columns zero
    pre = torch.load(rl_checkpoint, weights_only=False)
    at = runner.env.policy_obs_slices()["mpo"].start
    for key, model in (("actor_state_dict", runner.alg._raw_actor), ("critic_state_dict", runner.alg._raw_critic)):
        for k, v in model.state_dict().items():
            old = pre[key][k]
            if k == "mlp.0.weight":
                assert v.shape[1] == old.shape[1] + 3 and torch.all(v[:, at : at + 3] == 0)
                assert torch.equal(v[:, :at], old[:, :at]) and torch.equal(v[:, at + 3 :], old[:, at:])
            else:
                assert torch.equal(v, old), k
    counts = loop.buffer.counts.clone()
    runner.learn(1)
    torch.testing.assert_close(loop.buffer.counts, counts)  # frozen: no more inserts


def test_two_stage_stopped_in_stage_2_does_not_repeat_stage_1(tmp_path, monkeypatch, rl_checkpoint):
    """Stage 1's end state is saved (stage1.pt); the same command again restores it instead of
    collecting, and then continues exactly as the run that wrote it. A different run refuses it."""
    import dataclasses

    import run

    from warp_afford.tasks import TASKS

    monkeypatch.setitem(TASKS, "close_door", dataclasses.replace(TASKS["close_door"], success_threshold=10.0,
                                                                 episode_length=4))
    args = TWO_STAGE + ["--pretrained", rl_checkpoint, "--stage1-iterations", "2", "--max-iterations", "1",
                        "--log-dir", str(tmp_path / "ts")]
    first = run.main(args)
    assert (tmp_path / "ts" / "stage1.pt").is_file()
    want = {k: v.clone() for k, v in first.alg._raw_actor.state_dict().items()}
    monkeypatch.setattr(run, "_two_stage_collect", lambda *a, **k: pytest.fail("stage 1 ran again"))
    with pytest.raises(SystemExit, match="already holds a run"):  # stage-2 checkpoints exist: --resume them
        run.main(args)
    for f in (tmp_path / "ts").glob("*.pt"):  # as if stopped before stage 2's first checkpoint
        if f.name != "stage1.pt":
            f.unlink()
    again = run.main(args)
    assert again.loop.frozen and again.loop.num_cp_updates == 2
    got = again.alg._raw_actor.state_dict()
    assert all(torch.equal(got[k], want[k]) for k in want)
    with pytest.raises(SystemExit, match="stage 1 of a different run \\(differs in: stage1_iterations\\)"):
        other = list(args) + ["--overwrite"]  # a fresh run in the same dir: its stage1.pt is kept, and refused
        other[other.index("--stage1-iterations") + 1] = "3"
        run.main(other)


def test_two_stage_refuses_a_cp_that_was_never_trained(tmp_path, rl_checkpoint):
    import run

    # An untrained policy never closes the door: the gate never passes, stage 1 says so
    with pytest.raises(SystemExit, match="Contact Predictor was never trained in stage 1"):
        run.main(TWO_STAGE + ["--pretrained", rl_checkpoint, "--stage1-iterations", "1", "--max-iterations", "0",
                              "--log-dir", str(tmp_path / "ts")])


def test_two_stage_checks_the_pretrained_checkpoint(tmp_path):
    import run

    with pytest.raises(SystemExit, match="no such checkpoint"):
        run.main(TWO_STAGE + ["--pretrained", str(tmp_path / "nope.pt"), "--log-dir", str(tmp_path / "ts")])
    r = make_runner(tmp_path / "ours", "--task", "close_door", "--variant", "ours")
    r.save(str(tmp_path / "ours.pt"))
    with pytest.raises(SystemExit, match="trained with --task close_door --variant ours; two_stage needs a --variant rl"):
        run.main(TWO_STAGE + ["--pretrained", str(tmp_path / "ours.pt"), "--log-dir", str(tmp_path / "ts")])
    rl = make_runner(tmp_path / "rl", "--task", "close_door", "--variant", "rl")
    rl.save(str(tmp_path / "rl.pt"))
    with pytest.raises(SystemExit, match="trained without --value-norm and this two_stage run is with --value-norm popart"):
        run.main(TWO_STAGE + ["--pretrained", str(tmp_path / "rl.pt"), "--log-dir", str(tmp_path / "ts"), "--value-norm"])


def test_stage1_obs_zeroes_only_the_affordance_channel_of_a_copy():
    import run
    from tensordict import TensorDict

    pts = torch.rand(2, 5, 6)
    obs = TensorDict({"policy": torch.rand(2, 3), "points": pts}, batch_size=[2])
    out = run._stage1_obs(obs)
    assert torch.all(out["points"][..., 4] == 0) and torch.all(pts[..., 4] > 0)
    keep = [0, 1, 2, 3, 5]
    assert torch.equal(out["points"][..., keep], pts[..., keep]) and torch.equal(out["policy"], obs["policy"])


def test_widen_state_dict():
    from warp_afford.finetune import widen_state_dict

    old = {"w": torch.arange(6.0).view(2, 3), "b": torch.ones(2)}
    new = {"w": torch.full((2, 5), 9.0), "b": torch.zeros(2)}
    out = widen_state_dict(old, new, insert_at=1, n=2)
    assert torch.equal(out["w"], torch.tensor([[0.0, 0, 0, 1, 2], [3, 0, 0, 4, 5]])) and torch.equal(out["b"], old["b"])
    assert torch.equal(widen_state_dict(old, new, 3, 2)["w"][:, 3:], torch.zeros(2, 2))  # appended at the end
    with pytest.raises(ValueError, match=r"'w' has shape \(2, 3\); the model's is \(2, 4\)"):
        widen_state_dict(old, {"w": torch.zeros(2, 4), "b": torch.zeros(2)}, 1, 2)
    with pytest.raises(ValueError, match=r"missing \['c'\]"):
        widen_state_dict(old, dict(new, c=torch.zeros(1)), 1, 2)


def test_unknown_variant():
    from warp_afford.affordance.loop import AffordanceCfg

    with pytest.raises(ValueError, match="Unknown variant 'fancy'"):
        AffordanceCfg(variant="fancy")
    with pytest.raises(ValueError, match="Unknown raycast_scores 'cp'; choose one of canonical, per_step"):
        AffordanceCfg(raycast_scores="cp")
    with pytest.raises(ValueError, match="transfer_points must be at least 1, got 0"):
        AffordanceCfg(transfer_points=0)


@pytest.fixture
def short_episodes(monkeypatch):
    """close_door episodes of 8 steps: evaluation runs whole episodes, and the task's 192 steps with a
    PointNet per step take minutes on a CPU; the tables, splits and selection logic are the same."""
    import dataclasses

    from warp_afford.tasks import TASKS

    monkeypatch.setitem(TASKS, "close_door", dataclasses.replace(TASKS["close_door"], episode_length=8))


def test_eval_maps_and_export_commands(tmp_path, short_episodes, monkeypatch):
    """train/eval.py, train/affordance_maps.py and train/export_policy.py on a tiny checkpoint."""
    import affordance_maps
    import eval as eval_cmd
    import export_policy

    r = make_runner(tmp_path / "run", "--task", "close_door", "--variant", "ours")
    assert r.env.cfg.step_graph == "split"  # run.py's default step mode (the fastest with the loop, H100)
    r.learn(1)
    ck = str(tmp_path / "run" / "latest.pt")
    with pytest.raises(SystemExit, match="is given twice: each checkpoint counts as one seed"):
        eval_cmd.main(["--checkpoint", ck, ck, "--device", "cpu", "--num-objects", "1", "--episodes", "1",
                       "--out", str(tmp_path / "eval0")])
    with pytest.raises(SystemExit, match="is a run directory: pass one of its checkpoints"):
        eval_cmd.main(["--checkpoint", str(tmp_path / "run"), "--device", "cpu", "--out", str(tmp_path / "eval0")])
    with pytest.raises(SystemExit):
        eval_cmd.main(["--checkpoint", ck, "--episodes", "0", "--out", str(tmp_path / "eval0")])
    rows = eval_cmd.main(["--checkpoint", ck, "--device", "cpu", "--episodes", "1", "--splits", "train",
                          "--cloud-mode", "train", "--out", str(tmp_path / "eval")])
    assert len(rows) == 1 and rows[0]["seeds"] == 1 and rows[0]["train_asr"] is not None
    # the train split is the run's own objects (2 on this CPU run), not the whole shipped split
    trained = r.run_info["run_objects"]
    assert len(trained) == 2 and rows[0]["train_asr"] is not None
    per_obj = (tmp_path / "eval" / "per_object.csv").read_text().splitlines()
    assert sorted(line.split(",")[0] for line in per_obj[1:]) == sorted(trained)
    rows = eval_cmd.main(["--checkpoint", ck, "--device", "cpu", "--num-objects", "1", "--episodes", "1",
                          "--out", str(tmp_path / "eval")])
    assert (tmp_path / "eval" / "results.md").read_text().startswith("| task")
    assert "close_door" in (tmp_path / "eval" / "results.csv").read_text()
    assert rows[0]["clouds"] == "raycast"  # the default: true occlusion every step
    assert rows[0]["maps"] == "canonical"  # the maps this pre-sampled run trained with, carried onto the points
    rows = eval_cmd.main(["--checkpoint", ck, "--device", "cpu", "--num-objects", "1", "--episodes", "1",
                          "--splits", "test", "--cloud-mode", "train", "--out", str(tmp_path / "eval2")])
    assert rows[0]["clouds"] == "presampled" and "presampled" in (tmp_path / "eval2" / "per_object.csv").read_text()
    # --set: task fields for the evaluation. close_door starts 0.3 rad open: a threshold of 1 rad succeeds
    # at once, one below zero never; the override is a column, and tables of different overrides never pool
    one = ["--checkpoint", ck, "--device", "cpu", "--num-objects", "1", "--episodes", "1", "--splits", "train",
           "--cloud-mode", "train"]
    easy = eval_cmd.main(one + ["--set", "success_threshold=1.0", "--out", str(tmp_path / "easy")])
    hard = eval_cmd.main(one + ["--set", "success_threshold=-1.0", "--out", str(tmp_path / "hard")])
    assert easy[0]["set"] == "success_threshold=1.0" and easy[0]["train_asr"].mean == 1.0
    assert hard[0]["set"] == "success_threshold=-1.0" and hard[0]["train_asr"].mean == 0.0
    assert "success_threshold=1.0" in (tmp_path / "easy" / "per_object.csv").read_text()
    with pytest.raises(SystemExit, match="different task/variant/clouds/set"):
        eval_cmd.main(["--from-tables", str(tmp_path / "easy" / "per_object.csv"),
                       str(tmp_path / "hard" / "per_object.csv"), "--out", str(tmp_path / "pooled")])
    with pytest.raises(ValueError, match="--set cloud__num_points: not an evaluation override"):
        eval_cmd.main(one + ["--set", "cloud__num_points=64", "--out", str(tmp_path / "bad")])
    with pytest.raises(ValueError, match="no_such_field"):
        eval_cmd.main(one + ["--set", "no_such_field=1", "--out", str(tmp_path / "bad")])
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        eval_cmd.main(one + ["--set", "success_threshold", "--out", str(tmp_path / "bad")])
    # --actions sample: actions drawn from the policy's Gaussian (seeded: the same draws each time), not
    # its mean; a column of the tables, and a mean and a sample evaluation of one method never pool
    from warp_afford.env import AffordEnv

    seen = []
    step = AffordEnv.step

    def spy(self, actions):
        seen.append(actions.clone())
        return step(self, actions)

    monkeypatch.setattr(AffordEnv, "step", spy)
    runs = {}
    for kind, run in (("mean", "a"), ("mean", "b"), ("sample", "a"), ("sample", "b")):
        seen.clear()
        rows = eval_cmd.main(one + ["--actions", kind, "--out", str(tmp_path / f"act_{kind}_{run}")])
        assert rows[0]["actions"] == kind and len(seen) == 8  # one 8-step episode
        runs[kind, run] = torch.stack(seen)
    torch.testing.assert_close(runs["mean", "a"], runs["mean", "b"], rtol=0, atol=0)
    torch.testing.assert_close(runs["sample", "a"], runs["sample", "b"], rtol=0, atol=0)
    assert (runs["sample", "a"] - runs["mean", "a"]).abs().mean() > 0.3  # std 1.0 draws, far from the mean
    # --noise-scale S: mean + S * (draw - mean) from the same draws; S = 0 is exactly the mean action
    for scale in ("0", "0.5"):
        seen.clear()
        rows = eval_cmd.main(one + ["--actions", "sample", "--noise-scale", scale,
                                    "--out", str(tmp_path / f"act_scale_{scale}")])
        assert rows[0]["actions"] == f"sample x{scale}" and len(seen) == 8
        runs["scale", scale] = torch.stack(seen)
    torch.testing.assert_close(runs["scale", "0"], runs["mean", "a"], rtol=0, atol=0)  # the whole episode
    first = runs["mean", "a"][0]  # the first step sees the same observation in every run
    torch.testing.assert_close(runs["scale", "0.5"][0] - first, 0.5 * (runs["sample", "a"][0] - first))
    assert not torch.equal(runs["scale", "0.5"], runs["sample", "a"])
    monkeypatch.setattr(AffordEnv, "step", step)
    with pytest.raises(SystemExit, match="different task/variant/clouds/set/actions"):
        eval_cmd.main(["--from-tables", str(tmp_path / "act_sample_a" / "per_object.csv"),
                       str(tmp_path / "act_scale_0.5" / "per_object.csv"), "--out", str(tmp_path / "pooled3")])
    for bad, what in ((["--noise-scale", "0.5"], "use it with --actions sample"),
                      (["--actions", "sample", "--noise-scale", "-1"], "must be a finite number >= 0")):
        with pytest.raises(SystemExit):
            eval_cmd.main(one + bad + ["--out", str(tmp_path / "bad")])
        with pytest.raises(ValueError, match=what):
            eval_cmd.actions_label(*(("mean", 0.5) if "-1" not in bad else ("sample", -1.0)))
    assert ",sample," in (tmp_path / "act_sample_a" / "per_object.csv").read_text()
    with pytest.raises(SystemExit, match="different task/variant/clouds/set/actions"):
        eval_cmd.main(["--from-tables", str(tmp_path / "act_mean_a" / "per_object.csv"),
                       str(tmp_path / "act_sample_a" / "per_object.csv"), "--out", str(tmp_path / "pooled2")])
    with pytest.raises(SystemExit):
        eval_cmd.main(one + ["--actions", "mode", "--out", str(tmp_path / "bad")])
    affordance_maps.main(["--checkpoint", ck, "--split", "test", "--num-objects", "2", "--device", "cpu",
                          "--out", str(tmp_path / "maps")])
    pngs = sorted((tmp_path / "maps").glob("*.png"))
    assert len(pngs) == 2 and pngs[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "maps" / "maps.usda").exists()
    rows = (tmp_path / "maps" / "concentration.csv").read_text().splitlines()
    assert rows[0] == "object,concentration,mpo_handle_m,centroid_handle_m" and len(rows) == 3
    assert all(float(x) >= 0 for row in rows[1:] for x in row.split(",")[1:])
    out = tmp_path / "policy.pt"
    export_policy.main(["--checkpoint", ck, "--out", str(out)])
    m = torch.jit.load(str(out))
    obs = r.env.get_observations()
    obs_1d, points = r.alg.get_policy().export_inputs(obs)
    with torch.no_grad():
        ref = r.alg.get_policy()(obs)
        got = m(obs_1d, points)
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_multitask_one_hot_is_over_the_run_objects_in_training_and_evaluation(tmp_path, short_episodes):
    """The one-hot id indexes the run's object list (run_info['object_vocab']), so evaluating on a
    subset of them keeps the width and the codes; an object outside it is refused by name; the
    exported policy takes the same observation."""
    import eval as eval_cmd
    import export_policy

    from warp_afford.affordance.loop import AffordanceLoop

    r = make_runner(tmp_path / "mt", "--task", "close_door", "--variant", "multitask")
    vocab = r.run_info["object_vocab"]
    assert vocab == [o.name for o in r.env.scene.objects] and len(vocab) == 2
    names = [o.name for o in r.env.scene.objects]
    oh = AffordanceLoop._object_one_hot(r.env, vocab[::-1])  # reversed vocab: reversed codes
    want = torch.tensor([vocab[::-1].index(names[i]) for i in r.env.object_id.tolist()])
    assert oh.shape == (r.env.num_envs, 2) and torch.equal(oh.argmax(1), want)
    with pytest.raises(ValueError, match=r"object\(s\) \['" + names[0] + r"'\] are not among the 1 objects"):
        AffordanceLoop._object_one_hot(r.env, vocab[1:])
    r.learn(1)
    ck = str(tmp_path / "mt" / "latest.pt")
    rows = eval_cmd.main(["--checkpoint", ck, "--device", "cpu", "--num-objects", "1", "--episodes", "1",
                          "--splits", "train", "--cloud-mode", "train", "--out", str(tmp_path / "eval")])
    assert rows[0]["method"] == "multitask" and rows[0]["train_asr"] is not None  # width 2 from 1 object
    export_policy.main(["--checkpoint", ck, "--out", str(tmp_path / "mt.pt")])  # the one-hot keeps its width
    m = torch.jit.load(str(tmp_path / "mt.pt"))
    obs = r.env.get_observations()
    obs_1d, points = r.alg.get_policy().export_inputs(obs)
    with torch.no_grad():
        torch.testing.assert_close(m(obs_1d, points), r.alg.get_policy()(obs), rtol=1e-4, atol=1e-5)
    # the oracle trains on train and test objects (here 1 + 1); its test split is the test objects it coded
    from warp_afford.assets import shipped_split

    assert vocab[0] == shipped_split("door", "train")[0].name and vocab[1] == shipped_split("door", "test")[0].name
    eval_cmd.main(["--checkpoint", ck, "--device", "cpu", "--episodes", "1", "--splits", "test",
                   "--cloud-mode", "train", "--out", str(tmp_path / "eval2")])
    per_obj = (tmp_path / "eval2" / "per_object.csv").read_text().splitlines()[1:]
    assert [line.split(",")[0] for line in per_obj] == [vocab[1]]


def test_eval_select_best_checkpoint_of_a_run(tmp_path, short_episodes):
    """--select-best: a run directory's checkpoints are scored on the train objects and the best
    train ASR is reported (the later one on a tie); selection.csv lists the candidates."""
    import csv

    import eval as eval_cmd

    assert eval_cmd.pick_best([(50, 0.2), (100, 0.5), (150, 0.5), (200, 0.1)]) == 2
    assert eval_cmd.pick_best([(1, 0.0)]) == 0
    r = make_runner(tmp_path / "run", "--task", "close_door", "--variant", "rl")
    r.learn(3)
    run_dir = str(tmp_path / "run")
    names = lambda paths: [os.path.basename(p) for p in paths]  # noqa: E731
    assert names(eval_cmd.run_candidates(run_dir)) == ["model_1.pt", "model_2.pt", "model_3.pt"]
    assert names(eval_cmd.run_candidates(run_dir, every=2)) == ["model_1.pt", "model_3.pt"]
    os.remove(os.path.join(run_dir, "model_3.pt"))  # latest.pt (iteration 3) is then the newest
    assert names(eval_cmd.run_candidates(run_dir)) == ["model_1.pt", "model_2.pt", "latest.pt"]
    rows = eval_cmd.main(["--checkpoint", run_dir, "--select-best", "--device", "cpu", "--num-objects", "1",
                          "--episodes", "1", "--cloud-mode", "train", "--out", str(tmp_path / "eval")])
    assert rows[0]["seeds"] == 1 and rows[0]["test_asr"] is not None
    with open(tmp_path / "eval" / "selection.csv", newline="") as f:
        sel = list(csv.DictReader(f))
    assert [int(x["iteration"]) for x in sel] == [1, 2, 3] and sum(int(x["chosen"]) for x in sel) == 1
    chosen = next(x for x in sel if x["chosen"] == "1")
    assert float(chosen["train_asr"]) == max(float(x["train_asr"]) for x in sel)
    with pytest.raises(SystemExit, match="keep 'train' in --splits"):
        eval_cmd.main(["--checkpoint", run_dir, "--select-best", "--splits", "test", "--out", str(tmp_path / "e2")])


@pytest.mark.parametrize("cloud_mode", ["presampled", "raycast"])
def test_eval_reuses_one_env_across_a_runs_candidates_as_if_built_fresh(tmp_path, cloud_mode):
    """policy_env with a cache (--select-best's candidates of one run): the second checkpoint's
    evaluation on the env the first one used (after it stepped) sees exactly the observations
    (points, affordance channel, robot state) and rewards that a freshly built env gives it; the
    weights were swapped (its rollout differs from the other checkpoint's); other replicas miss."""
    import eval as eval_cmd

    r = make_runner(tmp_path / "run", "--task", "close_door", "--variant", "ours")
    r.learn(2)
    cks = [eval_cmd.load_checkpoint(str(tmp_path / "run" / f"model_{i}.pt"), "cpu") for i in (1, 2)]
    info = cks[0][1]
    objs = eval_cmd.split_objects(info, "door", "train")
    p0, p1 = (c[0]["affordance"]["predictor"] for c in cks)
    assert any(not torch.equal(p0[k], p1[k]) for k in p0)  # the CP trained between the two

    def roll(env, runner, steps=5):
        torch.manual_seed(0)
        env.reset()
        obs = env.get_observations()
        policy = runner.get_inference_policy("cpu")
        out = [obs.clone()]
        with torch.inference_mode():
            for _ in range(steps):
                obs, rew, dones, _ = env.step(policy(obs))
                out += [obs.clone(), rew.clone(), dones.clone()]
        return out

    def equal(a, b):
        return all((torch.equal(x[k], y[k]) for k in x.keys()) if hasattr(x, "keys") else torch.equal(x, y)
                   for x, y in zip(a, b))

    fresh = roll(*eval_cmd.build_policy_env(cks[1][0], info, objs, 1, "cpu", cloud_mode)[:2])
    cache: dict = {}
    env, runner, _ = eval_cmd.policy_env(cks[0][0], info, objs, 1, "cpu", cloud_mode, cache=cache)
    first = roll(env, runner)
    assert "hits" not in cache
    env2, runner2, _ = eval_cmd.policy_env(cks[1][0], info, objs, 1, "cpu", cloud_mode, cache=cache)
    assert env2 is env and cache["hits"] == 1
    again = roll(env2, runner2)
    assert equal(again, fresh)
    assert not equal(first, fresh)  # the other checkpoint's weights act differently
    other, _, _ = eval_cmd.policy_env(cks[1][0], info, objs, 2, "cpu", cloud_mode, cache=cache)
    assert other is not env and "hits" not in cache  # another env count: a fresh build replaces the cached one


def test_raycast_mode_scores_each_step_with_the_cp(tmp_path):
    r = make_runner(tmp_path, "--task", "open_door", "--cloud-mode", "raycast", "--raycast-scores", "per_step",
                    "--step-graph", "whole")
    assert r.loop.per_step_inference and not r.loop.transfers_scores
    assert r.env.cfg.step_graph is True  # --step-graph reaches the env (a CUDA-only choice; no effect here)
    obs = r.env.get_observations()
    n = r.env.clouds.num_object_points
    aff = obs["points"][:, :n, 4]
    assert torch.isfinite(aff).all() and (aff > 0).all() and (aff < 1).all()
    r.learn(1)
    assert r.completed_iterations == 1


def test_raycast_mode_carries_the_canonical_scores_onto_each_steps_points(tmp_path):
    """The default ray-cast path: per-object scores of the canonical cloud, carried onto the observed
    points part by part, also when the door has swung open; the MPO is the mean of the selected points."""
    import newton

    r = make_runner(tmp_path, "--task", "open_door", "--cloud-mode", "raycast")
    env, loop = r.env, r.loop
    assert loop.transfers_scores and not loop.per_step_inference and r.run_info["raycast_scores"] == "canonical"
    assert loop._transfer_ref.shape[1] == min(512, env.clouds.num_object_points)  # an FPS prefix of each cloud
    scores = loop.scores
    loop.scores.copy_(env.clouds.object_part_mask.float())  # 1 on every canonical door point, 0 on the base
    n = env.clouds.num_object_points
    for q_door in (0.0, 1.0):
        env._q[:, env.scene.part_dof_local] = q_door
        newton.eval_fk(env.model, env.state.joint_q, env.state.joint_qd, env.state)
        obs = env.get_observations()
        pts = obs["points"][:, :n]
        moving = pts[..., 3]
        assert (moving > 0.5).any() and (moving < 0.5).any()
        torch.testing.assert_close(pts[..., 4], moving)  # labels never mix: door points 1, base points 0
        torch.testing.assert_close(env.affordance, moving)
        sel = moving > 0.5
        want = (pts[..., :3] * sel[..., None]).sum(1) / sel.sum(1, keepdim=True)
        torch.testing.assert_close(env.mpo_robot, want, atol=1e-5, rtol=1e-5)
    r.learn(1)
    assert r.completed_iterations == 1 and "Affordance/cp_loss" in r.last_stats
    assert loop.scores is scores and not torch.equal(scores, env.clouds.object_part_mask.float())  # updated in place


def test_resume_keeps_the_runs_raycast_maps_unless_asked(tmp_path):
    """A resumed ray-cast run keeps the affordance maps its policy trained with; the flag overrides."""
    import run

    r = make_runner(tmp_path / "a", "--task", "open_door", "--cloud-mode", "raycast", "--raycast-scores", "per_step")
    r.learn(1)
    ck = str(tmp_path / "a" / "latest.pt")
    env, loop, cfg, info = run.build(args_for(tmp_path / "b", "--task", "open_door", "--cloud-mode", "raycast",
                                              "--resume", ck))
    assert loop.per_step_inference and info["raycast_scores"] == "per_step"
    env, loop, cfg, info = run.build(args_for(tmp_path / "c", "--task", "open_door", "--cloud-mode", "raycast",
                                              "--resume", ck, "--raycast-scores", "canonical"))
    assert loop.transfers_scores and info["raycast_scores"] == "canonical"
    env, loop, cfg, info = run.build(args_for(tmp_path / "d", "--task", "open_door", "--cloud-mode", "raycast"))
    assert loop.transfers_scores  # a new run: canonical


def test_resume_takes_the_runs_settings_and_log_dir_and_refuses_contradictions(tmp_path, capsys):
    """--resume alone continues the run as it was (task, variant, objects, envs, points, log dir from
    its checkpoint); a flag that contradicts the run is refused by name before any env is built; a
    fresh run never overwrites a log dir that holds one."""
    import run

    first = run.main(["--device", "cpu", "--task", "open_door", "--variant", "rl", "--num-objects", "2",
                      "--replicas", "1", "--num-points", "128", "--steps-per-env", "4", "--max-iterations", "1",
                      "--no-progress", "--log-dir", str(tmp_path / "od"), "--set", "success_fraction=0.5",
                      "--set", "episode_length=12"])
    assert first.env.max_episode_length == 12 and first.env.task.success_fraction == 0.5
    ck = str(tmp_path / "od" / "latest.pt")
    resumed = run.main(["--resume", ck, "--device", "cpu", "--max-iterations", "1", "--no-progress"])
    assert resumed.completed_iterations == 2 and resumed.save_dir == str(tmp_path / "od")
    info = resumed.run_info
    assert (info["task"], info["variant"], info["num_envs"], info["num_points"]) == ("open_door", "rl", 2, 128)
    assert info["run_objects"] == first.run_info["run_objects"]
    # --set is part of the run: recorded canonically, kept on resume, a different one refused
    assert info["set"] == ["episode_length=12", "success_fraction=0.5"] and resumed.env.max_episode_length == 12
    with pytest.raises(SystemExit, match=r"--set \['episode_length=20'\] \(the run: \['episode_length=12', "):
        run.main(["--resume", ck, "--device", "cpu", "--set", "episode_length=20"])
    import eval as eval_cmd  # evaluation keeps the run's --set (some change what the policy sees); its own on top

    one = ["--checkpoint", ck, "--device", "cpu", "--num-objects", "1", "--episodes", "1", "--splits", "train",
           "--cloud-mode", "train"]
    rows = eval_cmd.main(one + ["--out", str(tmp_path / "ev")])
    assert rows[0]["set"] == "episode_length=12;success_fraction=0.5"
    rows = eval_cmd.main(one + ["--set", "success_fraction=0.75", "--out", str(tmp_path / "ev2")])
    assert rows[0]["set"] == "episode_length=12;success_fraction=0.75"
    with pytest.raises(SystemExit, match="--set cloud__mode: use --cloud-mode"):
        run.main(["--device", "cpu", "--set", "cloud__mode=raycast", "--log-dir", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match=r"--task pull_drawer \(the run: open_door\); --num-points 256 \(the run: 128\)"):
        run.main(["--resume", ck, "--device", "cpu", "--task", "pull_drawer", "--num-points", "256"])
    with pytest.raises(SystemExit, match="no such checkpoint file"):
        run.main(["--resume", str(tmp_path / "nope.pt"), "--device", "cpu"])
    with pytest.raises(SystemExit, match="--num-envs 4 and --replicas 1: give one of them"):
        run.main(["--device", "cpu", "--num-envs", "4", "--replicas", "1"])
    with pytest.raises(SystemExit, match="already holds a run .latest.pt.: continue it with --resume"):
        run.main(["--device", "cpu", "--task", "open_door", "--variant", "rl", "--log-dir", str(tmp_path / "od")])
    with pytest.raises(SystemExit, match="your --objects .* \\(the run: the shipped objects\\)"):
        run.main(["--resume", ck, "--device", "cpu", "--objects", str(tmp_path)])
    assert sorted(p.name for p in (tmp_path / "od").glob("model_*.pt")) == ["model_1.pt", "model_2.pt"]
    fresh = run.main(["--device", "cpu", "--task", "open_door", "--variant", "rl", "--num-objects", "2", "--replicas", "1",
                      "--num-points", "128", "--steps-per-env", "4", "--max-iterations", "1", "--no-progress",
                      "--log-dir", str(tmp_path / "od"), "--overwrite"])
    assert fresh.completed_iterations == 1  # the old run's checkpoints are gone, not mixed in
    assert sorted(p.name for p in (tmp_path / "od").glob("model_*.pt")) == ["model_1.pt"]
    assert len(list((tmp_path / "od").glob("events.out.tfevents.*"))) == 1


def test_eval_uses_the_affordance_maps_the_run_trained_with():
    import eval as eval_cmd

    from warp_afford.affordance.loop import trained_raycast_scores

    assert trained_raycast_scores({"cloud_mode": "raycast", "raycast_scores": "canonical"}) == "canonical"
    assert trained_raycast_scores({"cloud_mode": "raycast"}) == "per_step"  # runs from before the setting
    assert trained_raycast_scores({"cloud_mode": "presampled"}) == "canonical"
    assert eval_cmd.build_parser().parse_args(["--checkpoint", "x"]).raycast_scores == "train"


def test_eval_ablate_shows_the_policy_the_runs_untrained_cp(tmp_path, short_episodes, rl_checkpoint):
    """--ablate: the run's initial CP (rebuilt from its seed, bitwise as run.py built it) scores the
    objects in place of the checkpoint's, for the affordance channel (map), the MPO (mpo) or both;
    the rest of what the policy sees stays the checkpoint's; the ablation is part of the maps column;
    what cannot be ablated is refused by name."""
    import eval as eval_cmd

    r = make_runner(tmp_path / "run", "--task", "close_door", "--variant", "ours")
    initial = {k: v.clone() for k, v in r.loop.predictor.state_dict().items()}  # before any CP update
    r.learn(1)
    ck, info = eval_cmd.load_checkpoint(str(tmp_path / "run" / "latest.pt"), "cpu")
    # A CP trained to score one region of each object (a synthetic DGT), so that its map and its MPO
    # differ from the initial CP's near-constant ones.
    p = r.loop.points_obj0
    dgt = ((p - p[:, :1]).norm(dim=-1) < 0.15).float()
    r.loop.trainer.rounds = 1
    for _ in range(20):
        r.loop.trainer.update(p, dgt, torch.ones(p.shape[0]))
    ck["affordance"]["predictor"] = r.loop.predictor.state_dict()
    objs = eval_cmd.split_objects(info, "door", "train")
    seen = {}
    for ablate in (None, "map", "mpo", "both", "map_shuffled"):
        env, runner, maps, loop = eval_cmd._build_policy_parts(ck, info, objs, 2, "cpu", "presampled", ablate=ablate)
        assert all(torch.equal(loop.initial_predictor_state[k], initial[k]) for k in initial)
        env.reset()
        seen[ablate] = (env.affordance.clone(), env.mpo_robot.clone(), env.get_observations().clone(), maps)

    def same(a, b):  # observations are TensorDicts
        return all(torch.equal(a[k], b[k]) for k in a.keys())

    none, abl_map, abl_mpo, both = (seen[a] for a in (None, "map", "mpo", "both"))
    assert none[3] == "canonical" and abl_map[3] == "canonical (map: untrained CP)"
    assert abl_mpo[3] == "canonical (MPO: untrained CP)" and both[3] == "canonical (map and MPO: untrained CP)"
    assert not torch.equal(none[0], both[0]) and not torch.equal(none[1], both[1])  # the two CPs differ
    assert torch.equal(abl_map[0], both[0]) and torch.equal(abl_map[1], none[1])  # map: channel ablated, MPO kept
    assert torch.equal(abl_mpo[0], none[0]) and torch.equal(abl_mpo[1], both[1])  # mpo: the other way round
    for a in ("map", "mpo", "both", "map_shuffled"):
        assert not same(seen[a][2], none[2])  # the observation changed ...
    # map_shuffled: each env's channel holds its own object's trained scores, permuted; the MPO is kept
    shuf = seen["map_shuffled"]
    assert shuf[3] == "canonical (map: trained scores shuffled over each object's points)"
    assert torch.equal(shuf[1], none[1]) and not torch.equal(shuf[0], none[0])
    assert torch.equal(shuf[0].sort(1).values, none[0].sort(1).values)
    # ... and "both" is exactly a checkpoint whose CP never trained
    untrained = dict(ck, affordance=dict(ck["affordance"], predictor=initial))
    env, _, _, _ = eval_cmd._build_policy_parts(untrained, info, objs, 2, "cpu", "presampled")
    env.reset()
    assert same(env.get_observations(), both[2])
    # the command: a column of the tables, never pooled with an unablated evaluation
    one = ["--checkpoint", str(tmp_path / "run" / "latest.pt"), "--device", "cpu", "--num-objects", "1",
           "--episodes", "1", "--splits", "train", "--cloud-mode", "train"]
    rows = eval_cmd.main(one + ["--ablate", "map", "--out", str(tmp_path / "e_map")])
    assert rows[0]["maps"] == "canonical (map: untrained CP)"
    eval_cmd.main(one + ["--out", str(tmp_path / "e_none")])
    with pytest.raises(SystemExit, match="different task/variant/clouds/set/actions"):
        eval_cmd.main(["--from-tables", str(tmp_path / "e_map" / "per_object.csv"),
                       str(tmp_path / "e_none" / "per_object.csv"), "--out", str(tmp_path / "pooled")])
    with pytest.raises(SystemExit, match="--ablate mpo: ray-cast clouds take the MPO from the observed map"):
        eval_cmd.main(one[:-2] + ["--cloud-mode", "raycast", "--ablate", "mpo", "--out", str(tmp_path / "bad")])
    with pytest.raises(SystemExit, match="variant 'rl' shows its policy no affordance to ablate"):
        eval_cmd.main(["--checkpoint", rl_checkpoint, "--device", "cpu", "--num-objects", "1", "--episodes", "1",
                       "--ablate", "both", "--out", str(tmp_path / "bad")])
    with pytest.raises(SystemExit):
        eval_cmd.main(one + ["--ablate", "cp", "--out", str(tmp_path / "bad")])
    # ray-cast clouds: "both" loads the initial CP itself, which scores the transferred maps
    env, _, maps, loop = eval_cmd._build_policy_parts(ck, info, objs, 1, "cpu", "raycast", ablate="both")
    assert maps == "canonical (map and MPO: untrained CP)"
    assert all(torch.equal(loop.predictor.state_dict()[k], initial[k]) for k in initial)


def test_wall_clock_budget_stops_after_the_iteration_that_passes_it(tmp_path):
    r = make_runner(tmp_path, "--task", "pull_drawer", "--variant", "rl")
    r.max_seconds = 0.0
    r.learn(5)
    assert r.completed_iterations == 1 and (tmp_path / "model_1.pt").exists()


def test_scripted_contacts_fill_the_buffer_and_dgt_peaks_at_the_handle():
    """Physics contacts of a scripted push land in the contact buffer; the DGT peaks near the handle."""
    from conftest import small_env

    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop
    from warp_afford.scripted import ScriptedPolicy

    env = small_env("close_door", [0, 1], cloud__num_points=512, cloud__num_surface=2048)
    loop = AffordanceLoop(env, AffordanceCfg(variant="ours", cp_small=True))
    pol = ScriptedPolicy(env)
    for _ in range(120):
        env.step(pol())
    counts = loop.buffer.counts
    assert (counts > 0).all(), counts
    dgt = loop.dgt()
    assert torch.isfinite(dgt).all() and torch.allclose(dgt.amax(1), torch.ones(2), atol=1e-4)
    # Points with the highest DGT lie close to the annotated handle (part frame, closed pose).
    for k in range(2):
        top = loop.points_part0[k][dgt[k] > 0.9]
        d = torch.linalg.norm(top - loop.handle_center_p[k], dim=1)
        assert d.mean() < 0.12, (k, d.mean())


def test_nan_in_env_outputs_raises_at_the_end_of_the_iteration(tmp_path):
    runner = make_runner(tmp_path, "--variant", "rl")
    env = runner.env
    real_step = env.step
    calls = []

    def nan_step(actions):
        obs, rew, dones, extras = real_step(actions)
        calls.append(1)
        if len(calls) == 2:
            rew = rew.clone()
            rew[0] = float("nan")
        return obs, rew, dones, extras

    env.step = nan_step
    with pytest.raises(ValueError, match=r"NaN in the env outputs \['rewards'\]"):
        runner.learn(1)


def test_episode_stats_reach_the_logger_without_per_step_syncs(tmp_path):
    runner = make_runner(tmp_path, "--variant", "rl", "--steps-per-env", "6")
    runner.env.max_episode_length = 5  # episodes end inside the first iteration
    runner.learn(1)
    lens = list(runner.logger.lenbuffer)
    assert lens and all(n == 5.0 for n in lens) and len(lens) == runner.env.num_envs
    assert len(runner.logger.rewbuffer) == runner.env.num_envs


def test_profile_writes_stage_times(tmp_path):
    import json

    runner = make_runner(tmp_path, "--variant", "ours")
    runner.profile = True
    runner.learn(2)
    perf = json.load(open(os.path.join(str(tmp_path), "perf.json")))
    ms = perf["ms_per_iteration"]
    assert perf["iterations_timed"] == 1 and perf["env_steps_per_s"] > 0
    assert set(ms) == {"act", "env_step", "storage", "returns", "ppo_update", "cp_update"}
    assert all(v >= 0 for v in ms.values())
    assert not os.path.exists(os.path.join(str(tmp_path), "torch_profile.txt"))  # only where asked


def test_torch_profile_records_one_iteration_with_its_stages(tmp_path):
    import run

    from warp_afford.timing import STAGES, IterationProfile

    runner = make_runner(tmp_path, "--variant", "ours")
    runner.torch_profile_iteration = 1  # the second iteration of this learn() call
    runner.learn(2)
    text = open(os.path.join(str(tmp_path), "torch_profile.txt")).read()
    assert text.startswith("iteration 1 (2 envs x 4 steps, device cpu)")
    assert "== by self cpu time" in text and "== by total cpu time" in text
    for name in STAGES:  # every stage's label is in the table, with the operators that ran inside it
        assert f"\n{name} " in text or f" {name} " in text, name
    assert "aten::" in text
    assert "(no device kernels recorded: a CPU run)" in text  # the busy-time section needs CUDA events
    with pytest.raises(ValueError, match="unknown stage 'update'"):
        IterationProfile.stage(object(), "update")
    with pytest.raises(SystemExit, match=r"--torch-profile 2: give an iteration of this run, 0 to 1 \(it runs 2"):
        run.main(["--device", "cpu", "--num-objects", "2", "--replicas", "1", "--steps-per-env", "2",
                  "--num-points", "128", "--no-progress", "--log-dir", str(tmp_path / "r"), "--max-iterations", "2",
                  "--torch-profile", "2"])


def test_device_busy_is_the_kernels_union_within_each_stages_spans():
    """``covered`` against a brute-force count on an integer grid (random intervals, nested, touching,
    outside the windows, empty); ``device_busy`` on hand-made profiler events: a stage's spans merged,
    annotations not counted as work, kernels of any stream counted once where they overlap."""
    import random
    from types import SimpleNamespace

    import numpy as np
    from torch.autograd import DeviceType

    from warp_afford.timing import covered, device_busy, merged

    rng = random.Random(0)
    for _ in range(200):
        wins = [tuple(sorted(rng.sample(range(100), 2))) for _ in range(rng.randint(0, 3))]
        ivs = [tuple(sorted(rng.sample(range(100), 2))) for _ in range(rng.randint(0, 8))]
        grid_w, grid_i = np.zeros(100, bool), np.zeros(100, bool)
        for a, b in wins:
            grid_w[a:b] = True
        for a, b in ivs:
            grid_i[a:b] = True
        assert covered(wins, ivs) == float(np.sum(grid_w & grid_i)), (wins, ivs)
    assert merged([(0, 2), (2, 3), (5, 4), (1, 1)]) == [(0.0, 3.0)]  # touching joined, reversed / empty dropped
    assert covered([], [(0, 5)]) == 0.0 and covered([(0, 5)], []) == 0.0

    def ev(name, a, b, dev=DeviceType.CUDA, note=False):
        return SimpleNamespace(name=name, time_range=SimpleNamespace(start=a, end=b), device_type=dev,
                               is_user_annotation=note)

    events = [ev("ppo_update", 0, 100, note=True), ev("ppo_update", 50, 150, note=True),  # two spans: 0-150
              ev("k1", 10, 40), ev("k2", 30, 60), ev("k3", 140, 200),  # busy 10-60 and 140-150 inside it
              ev("act", 300, 310, note=True), ev("k4", 300, 305),
              ev("ppo_update", 0, 1000, dev=DeviceType.CPU)]  # the host-side range: not a device span
    assert device_busy(events, ("act", "ppo_update", "returns")) == {"ppo_update": (150.0, 60.0), "act": (10.0, 5.0)}
    assert device_busy([ev("ppo_update", 0, 9, dev=DeviceType.CPU)], ("ppo_update",)) == {}


def test_bench_policy_smoke():
    import bench_policy

    res = bench_policy.main(["--batch", "2", "--points", "16", "--modes", "fp32", "bf16", "--iters", "1"])
    assert [r["mode"] for r in res["rows"]] == ["fp32", "bf16"]
    assert [r["ran"] for r in res["rows"]] == ["fp32 eager (CPU)"] * 2  # not labelled as what did not run
    assert all(r["train_ms"] > 0 and r["infer_ms"] > 0 for r in res["rows"])


def test_bench_cp_smoke(tmp_path):
    import json

    import bench_cp

    out = tmp_path / "cp.json"
    res = bench_cp.main(["--objects", "3", "--points", "64", "--batch", "2", "--iters", "1", "--small", "--out", str(out)])
    row = res["rows"][0]
    assert row["update_steps"] == 2 * 2  # 2 rounds x ceil(3 / 2) minibatches
    assert all(row[k] > 0 for k in ("update_ms", "predict_ms", "recalibrate_bn_ms", "train_step_ms"))
    assert len(row["fps_ms"]) == len(row["ball_query_ms"]) > 0
    assert json.load(open(out))["objects"] == 3
    cloud = bench_cp.box_surface_clouds(2, 50, seed=1)
    assert cloud.shape == (2, 50, 3)
    # every point lies on a face of its box: one coordinate at the box's extent
    on_face = (abs(abs(cloud) - abs(cloud).max(axis=1, keepdims=True)) < 1e-6).any(-1)
    assert on_face.all()


def test_fresh_runs_start_envs_out_of_phase(tmp_path):
    runner = make_runner(tmp_path, "--variant", "rl")
    env = runner.env
    torch.manual_seed(0)
    runner.learn(1, init_at_random_ep_len=True)
    lens = env.episode_length_buf.clone()
    assert len(set(lens.tolist())) > 1  # no longer in lock step (4 steps from random starts)
    assert int(lens.max()) < env.max_episode_length


def test_runner_cfg_per_device(monkeypatch):
    # The CUDA branch is plain config arithmetic: checked here without a GPU (a regression: the
    # minibatch cap was once applied only together with --compile-policy).
    import run

    p = run.build_parser()
    monkeypatch.setattr(run, "triton_available", lambda: True)
    cfg, precision, comp = run.runner_cfg(p.parse_args([]), 4092, cpu=False)
    # CUDA defaults: bf16 autocast, compiled encoder for the update (at 4092 envs' 8184-sample minibatches
    # its max-pooled half through the argmax points, its first layer as Triton kernels), fused kernels for acting
    assert (precision, comp) == ("bf16", "compile+critical-max+fl-kernel+fused-act")
    assert cfg["actor"]["pointnet_cfg"]["fused_inference"] and not cfg["actor"]["pointnet_cfg"]["fused"]
    _, _, comp = run.runner_cfg(p.parse_args(["--no-fused-act"]), 4092, cpu=False)
    assert comp == "compile+critical-max+fl-kernel"
    monkeypatch.setattr(run, "triton_available", lambda: False)
    cfg, precision, comp = run.runner_cfg(p.parse_args([]), 4092, cpu=False)
    assert comp == "compile+critical-max"  # no Triton: the compiled encoder acts too, nn.Linear's first layer
    assert cfg["algorithm"]["num_mini_batches"] == 8  # 4092 x 16 samples, at most 8192 per minibatch
    assert cfg["actor"]["pointnet_cfg"] == cfg["critic"]["pointnet_cfg"]
    assert cfg["actor"]["pointnet_cfg"]["precision"] == "bf16" and cfg["actor"]["pointnet_cfg"]["compile"]
    cfg, _, comp = run.runner_cfg(p.parse_args(["--minibatch-envs", "4096", "--no-compile-policy"]), 4092, cpu=False)
    assert cfg["algorithm"]["num_mini_batches"] == 16 and comp == "eager+critical-max"  # 4092 per minibatch >= 1408
    monkeypatch.setattr(run, "triton_available", lambda: True)
    assert cfg["actor"]["pointnet_cfg"]["compile"] is False
    cfg, precision, comp = run.runner_cfg(p.parse_args(["--precision", "tf32"]), 352, cpu=False)
    assert precision == "tf32" and cfg["actor"]["pointnet_cfg"]["precision"] == "fp32"
    assert cfg["algorithm"]["num_mini_batches"] == 8  # never fewer than the reference's 8
    cfg, precision, comp = run.runner_cfg(p.parse_args([]), 4, cpu=True)
    assert (precision, comp, cfg["algorithm"]["num_mini_batches"]) == ("fp32", "eager", 2)
    _, _, comp = run.runner_cfg(p.parse_args(["--compile-policy"]), 4, cpu=True)
    assert comp == "compile"  # an explicit request is honoured on the CPU too
    cfg, _, comp = run.runner_cfg(p.parse_args(["--fused-policy"]), 4092, cpu=False)
    assert comp == "fused" and cfg["actor"]["pointnet_cfg"]["fused"] and cfg["critic"]["pointnet_cfg"]["fused"]
    with pytest.raises(SystemExit, match="--fused-policy needs a CUDA device"):
        run.runner_cfg(p.parse_args(["--fused-policy"]), 4, cpu=True)
    cfg, _, comp = run.runner_cfg(p.parse_args(["--fused-act"]), 352, cpu=False)
    assert comp == "compile+fused-act" and cfg["actor"]["pointnet_cfg"]["fused_inference"]
    assert not cfg["actor"]["pointnet_cfg"]["fused"] and cfg["critic"]["pointnet_cfg"]["fused_inference"]
    cfg, _, comp = run.runner_cfg(p.parse_args(["--fused-policy", "--fused-bwd-warps", "8"]), 4092, cpu=False)
    assert cfg["actor"]["pointnet_cfg"]["fused_bwd_warps"] == 8
    assert cfg["actor"]["pointnet_cfg"]["max_backward"] == "dense"
    cfg, _, comp = run.runner_cfg(p.parse_args(["--policy-max-backward", "critical"]), 352, cpu=False)
    assert comp == "compile+critical-max+fused-act"  # asked for at 352 envs, where auto keeps dense
    assert cfg["actor"]["pointnet_cfg"]["max_backward"] == cfg["critic"]["pointnet_cfg"]["max_backward"] == "critical"
    cfg, _, comp = run.runner_cfg(p.parse_args(["--policy-max-backward", "critical"]), 4, cpu=True)
    assert comp == "eager+critical-max" and cfg["actor"]["pointnet_cfg"]["max_backward"] == "critical"
    assert cfg["actor"]["pointnet_cfg"]["compile_mode"] is None  # inductor's default unless asked
    cfg, _, comp = run.runner_cfg(p.parse_args(["--policy-compile-mode", "max-autotune-no-cudagraphs"]), 352, cpu=False)
    assert comp == "compile+autotune+fused-act"
    assert cfg["actor"]["pointnet_cfg"]["compile_mode"] == cfg["critic"]["pointnet_cfg"]["compile_mode"] == (
        "max-autotune-no-cudagraphs")
    for bad in (["--no-compile-policy"], ["--fused-policy"], []):
        with pytest.raises(SystemExit, match="--policy-compile-mode max-autotune-no-cudagraphs: "):
            run.runner_cfg(p.parse_args(["--policy-compile-mode", "max-autotune-no-cudagraphs", *bad]), 4,
                           cpu=not bad)
    assert cfg["actor"]["pointnet_cfg"]["first_layer_kernel"] is False  # off at 352 envs unless asked
    cfg, _, comp = run.runner_cfg(p.parse_args(["--policy-first-layer-kernel", "--policy-max-backward", "critical"]),
                                  352, cpu=False)
    assert comp == "compile+critical-max+fl-kernel+fused-act"
    assert cfg["actor"]["pointnet_cfg"]["first_layer_kernel"] is cfg["critic"]["pointnet_cfg"]["first_layer_kernel"] is True
    with pytest.raises(SystemExit, match="--policy-first-layer-kernel needs a CUDA device"):
        run.runner_cfg(p.parse_args(["--policy-first-layer-kernel"]), 4, cpu=True)
    with pytest.raises(SystemExit, match="--policy-first-layer-kernel implements ReLU only, not elu"):
        run.runner_cfg(p.parse_args(["--policy-first-layer-kernel", "--encoder-activation", "elu"]), 4092, cpu=False)
    from warp_afford.models.pointnet import COMPILE_MODES, MAX_BACKWARDS, PointNetEncoder

    choices = next(a.choices for a in p._actions if a.dest == "policy_max_backward")
    assert tuple(choices) == ("auto", *MAX_BACKWARDS)  # spelled out in run.py as well
    with pytest.raises(ValueError, match="compile_mode must be one of .*got 'max-autotune'"):
        PointNetEncoder(6, compile_mode="max-autotune")
    choices = next(a.choices for a in p._actions if a.dest == "policy_compile_mode")
    assert tuple(choices) == ("default", *COMPILE_MODES[1:])  # run.py spells the choices out (lazy imports)
    with pytest.raises(ValueError, match="fused_bwd_warps must be 4 or 8, got 3"):
        PointNetEncoder(6, fused_bwd_warps=3)
    assert PointNetEncoder(6, fused=True, fused_bwd_warps=8).fused_bwd_warps == 8
    cfg, _, comp = run.runner_cfg(p.parse_args(["--fused-policy", "--fused-backward", "gemm"]), 4092, cpu=False)
    assert comp == "fused-gemm-bwd" and cfg["actor"]["pointnet_cfg"]["fused_backward"] == "gemm"
    cfg, _, comp = run.runner_cfg(p.parse_args(["--fused-policy", "--fused-backward", "gemm_graph", "--gemm-chunk", "32"]),
                                  4092, cpu=False)
    assert comp == "fused-gemm-graph-bwd" and cfg["critic"]["pointnet_cfg"]["gemm_chunk"] == 32
    assert PointNetEncoder(6, fused=True, fused_backward="gemm_graph", gemm_chunk=32).gemm_chunk == 32
    with pytest.raises(ValueError, match="gemm_chunk must be >= 1 cloud, got 0"):
        PointNetEncoder(6, gemm_chunk=0)
    with pytest.raises(ValueError, match=r"backward must be one of \['fused', 'gemm', 'gemm_graph'\], got 'dense'"):
        PointNetEncoder(6, fused_backward="dense")
    from warp_afford.models.fused_pointnet import BACKWARDS, GEMM_CHUNK  # run.py spells the choices out (lazy imports)

    cfg, _, _ = run.runner_cfg(p.parse_args([]), 4092, cpu=False)  # the chunk default lives in one place
    assert cfg["actor"]["pointnet_cfg"]["gemm_chunk"] is None
    assert PointNetEncoder(6, **{k: v for k, v in cfg["actor"]["pointnet_cfg"].items()
                                 if k in ("gemm_chunk", "fused_backward")}).gemm_chunk == GEMM_CHUNK
    assert f"GEMM_CHUNK, {GEMM_CHUNK}" in [a for a in p._actions if a.dest == "gemm_chunk"][0].help

    (action,) = [a for a in p._actions if a.dest == "fused_backward"]
    assert tuple(action.choices) == BACKWARDS
    with pytest.raises(SystemExit, match="--fused-act needs a CUDA device"):
        run.runner_cfg(p.parse_args(["--fused-act"]), 4, cpu=True)


def test_fast_update_is_the_cuda_default_from_its_minibatch_size(monkeypatch):
    # --policy-max-backward auto and the first-layer kernels' default: session 47's fast PPO update
    # (1.24-1.30x end to end at 4092 envs, H200) where a minibatch holds >= FAST_UPDATE_MINIBATCH
    # samples (1408: the smallest size where it measured faster, H200, session 48), dense without the
    # kernels below it (352 envs: 704, where it measured slower) and on the CPU.
    import run

    p = run.build_parser()
    monkeypatch.setattr(run, "triton_available", lambda: True)

    def update(argv, envs, cpu=False):
        cfg, _, _ = run.runner_cfg(p.parse_args(argv), envs, cpu=cpu)
        pc = cfg["actor"]["pointnet_cfg"]
        assert pc == cfg["critic"]["pointnet_cfg"]
        return pc["max_backward"], pc["first_layer_kernel"]

    assert run.FAST_UPDATE_MINIBATCH == 1408
    assert update([], 4092) == ("critical", True)  # 4092 x 16 / 8 = 8184 samples per minibatch
    assert update([], 704) == ("critical", True)  # 1408: exactly at the threshold
    assert update([], 703) == ("dense", False)  # 1406
    assert update([], 352) == ("dense", False)
    assert update(["--steps-per-env", "32"], 352) == ("critical", True)  # 352 x 32 / 8 = 1408
    assert update(["--minibatch-envs", "1000"], 704) == ("dense", False)  # 12 minibatches of 938
    assert update([], 4092, cpu=True) == ("dense", False)
    assert update(["--fused-policy"], 4092) == ("dense", False)  # the fused kernels have their own backward
    args = p.parse_args([])
    args.resume_num_mini_batches = 64  # a resumed run keeps its minibatches: 1023 samples each, below the threshold
    cfg, _, comp = run.runner_cfg(args, 4092, cpu=False)
    assert cfg["algorithm"]["num_mini_batches"] == 64 and comp == "compile+fused-act"
    # each flag still decides alone where given
    assert update(["--no-policy-first-layer-kernel"], 4092) == ("critical", False)
    assert update(["--policy-max-backward", "dense"], 4092) == ("dense", True)
    assert update(["--policy-max-backward", "critical"], 352) == ("critical", False)
    assert update(["--policy-first-layer-kernel"], 352) == ("dense", True)
    # the kernels' default needs a ReLU encoder and Triton; auto then leaves them off (no error)
    assert update(["--encoder-activation", "elu"], 4092) == ("critical", False)
    monkeypatch.setattr(run, "triton_available", lambda: False)
    assert update([], 4092) == ("critical", False)
    with pytest.raises(SystemExit, match="--policy-first-layer-kernel needs a CUDA device"):
        update(["--policy-first-layer-kernel"], 4092, cpu=True)  # asked for: refused, as before
    assert run.fast_update_for(8184 * 8, 8, cpu=False) and not run.fast_update_for(0, 8, cpu=False)


def test_curves_joins_resumed_event_files(tmp_path, capsys):
    """train/curves.py: two event files of one run (a resume) make one curve; a missing log dir is named."""
    import sys

    from torch.utils.tensorboard import SummaryWriter

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "train"))
    import curves

    run = tmp_path / "pull_drawer_ours_s0"
    for part, steps in enumerate((range(0, 3), range(3, 5))):
        w = SummaryWriter(str(run), filename_suffix=f".{part}")
        for s in steps:
            w.add_scalar("Episode/success_rate", 0.1 * s, s)
        w.close()
    out = tmp_path / "c.csv"
    data = curves.main([str(run), "--out", str(out), "--tag", "Episode/success_rate", "--window", "2"])
    assert sorted(data["pull_drawer_ours_s0"]["Episode/success_rate"]) == [0, 1, 2, 3, 4]
    rows = out.read_text().splitlines()
    assert rows[0] == "iteration,pull_drawer_ours_s0:Episode/success_rate" and rows[5] == "4,0.4"
    assert "0.050 0.250 0.400" in capsys.readouterr().out
    with pytest.raises(FileNotFoundError, match="no TensorBoard event files"):
        curves.read_run(str(tmp_path / "nope"), ("Episode/success_rate",))
    # A tag ending in * takes every tag with that prefix (the per-family success rates).
    fam = tmp_path / "pull_drawer_rl_s1"
    w = SummaryWriter(str(fam))
    for s in range(4):
        w.add_scalar("Episode/success_rate", 0.5, s)
        w.add_scalar("Episode/success_rate_drawer", 1.0, s)
        w.add_scalar("Episode/success_rate_drawer_with_door", 0.0, s)
    w.close()
    data = curves.main([str(fam), "--out", str(out), "--tag", "Episode/success_rate", "--tag", "Episode/success_rate_*",
                        "--window", "2"])
    assert sorted(data["pull_drawer_rl_s1"]) == ["Episode/success_rate", "Episode/success_rate_drawer",
                                                 "Episode/success_rate_drawer_with_door"]
    assert out.read_text().splitlines()[1] == "0,0.5,1,0"
    printed = capsys.readouterr().out
    assert "  drawer: 1.000 1.000" in printed and "  drawer_with_door: 0.000 0.000" in printed


def test_eval_writes_the_comparison_with_the_baseline(tmp_path, monkeypatch):
    """eval.py with seeds of two variants: comparison.md / .csv hold each method against --baseline
    (the per-checkpoint evaluation is replaced by hand-made tables; the metrics are tested in
    test_metrics.py)."""
    import eval as eval_cmd

    from warp_afford.metrics import ObjectSuccess

    wins = {"ours_s0": 8, "ours_s1": 7, "ours_s2": 6, "rl_s0": 1, "rl_s1": 0, "rl_s2": 2}

    def fake(path, split, *a, **k):
        rows = [ObjectSuccess(i, split, 8, wins[path] if i == 0 else 0) for i in range(2)]
        return rows, {"task": "pull_drawer", "variant": path.split("_")[0], "eval_cloud_mode": "presampled"}

    monkeypatch.setattr(eval_cmd, "evaluate_checkpoint", fake)
    eval_cmd.main(["--checkpoint", *wins, "--out", str(tmp_path)])
    md = (tmp_path / "comparison.md").read_text()
    assert "Against rl" in md and "| pull_drawer | ours | rl | train_asr | 3 vs 3 |" in md
    csv = (tmp_path / "comparison.csv").read_text().splitlines()
    row = dict(zip(csv[0].split(","), csv[1].split(",")))
    assert row["metric"] == "train_asr" and float(row["p_value"]) == pytest.approx(0.1)
    assert float(row["difference"]) == pytest.approx((21 - 3) / 3 / 8 / 2)  # seed means of ASR over 2 objects
    eval_cmd.main(["--checkpoint", "ours_s0", "ours_s1", "--out", str(tmp_path / "one")])
    assert not (tmp_path / "one" / "comparison.md").exists()  # no baseline among the checkpoints
    # the variants evaluated in separate processes, then joined from their per-object tables
    for v in ("ours", "rl"):
        eval_cmd.main(["--checkpoint", *(k for k in wins if k.startswith(v)), "--out", str(tmp_path / v)])
    eval_cmd.main(["--from-tables", str(tmp_path / "ours" / "per_object.csv"), str(tmp_path / "rl" / "per_object.csv"),
                   "--out", str(tmp_path / "joined")])
    assert (tmp_path / "joined" / "comparison.csv").read_text() == (tmp_path / "comparison.csv").read_text()
    assert (tmp_path / "joined" / "results.csv").read_text() == (tmp_path / "results.csv").read_text()
    (tmp_path / "bad.csv").write_text("object,split\nx,train\n")
    with pytest.raises(SystemExit, match="not a per_object.csv of train/eval.py"):
        eval_cmd.main(["--from-tables", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "bad")])


def test_eval_writes_asr_per_object_family(tmp_path, monkeypatch):
    """families.md / .csv: per method and family, the mean over seeds of each seed's ASR over that
    family's objects; kept through --from-tables (and, for tables without the column, taken from
    the shipped objects' variants); no table when every object is of one family."""
    import eval as eval_cmd

    from warp_afford.metrics import ObjectSuccess

    fam = {"a0": "drawer", "a1": "drawer", "b0": "drawer_with_door"}
    wins = {"ours_s0": {"a0": 8, "a1": 4, "b0": 0}, "ours_s1": {"a0": 0, "a1": 0, "b0": 8},
            "rl_s0": {"a0": 2, "a1": 2, "b0": 2}}

    def fake(path, split, *a, **k):
        rows = [ObjectSuccess(o, split, 8, n) for o, n in wins[path].items()] if split == "train" else []
        return rows, {"task": "pull_drawer", "variant": path.split("_")[0], "seed": int(path[-1]),
                      "eval_cloud_mode": "presampled", "object_families": dict(fam)}

    monkeypatch.setattr(eval_cmd, "evaluate_checkpoint", fake)
    eval_cmd.main(["--checkpoint", *wins, "--splits", "train", "--out", str(tmp_path / "e")])
    rows = (tmp_path / "e" / "families.csv").read_text().splitlines()
    got = {tuple(r.split(",")[:3]): r.split(",")[3:] for r in rows[1:]}
    assert rows[0] == "task,method,family,seeds,objects,train_asr_mean,train_asr_std,train_asr_n"
    ours_drawer = got[("pull_drawer", "ours", "drawer")]  # seeds: (1 + 0.5) / 2 = 0.75 and 0
    assert ours_drawer[:2] == ["2", "2"] and float(ours_drawer[2]) == pytest.approx(0.375)
    assert float(ours_drawer[3]) == pytest.approx(0.75 / 2 ** 0.5)  # sample std of 0.75 and 0
    assert float(got[("pull_drawer", "ours", "drawer_with_door")][2]) == pytest.approx(0.5)
    assert float(got[("pull_drawer", "rl", "drawer_with_door")][2]) == pytest.approx(0.25)
    assert "family" in (tmp_path / "e" / "per_object.csv").read_text().splitlines()[0]
    eval_cmd.main(["--from-tables", str(tmp_path / "e" / "per_object.csv"), "--splits", "train",
                   "--out", str(tmp_path / "j")])
    assert (tmp_path / "j" / "families.csv").read_text() == (tmp_path / "e" / "families.csv").read_text()
    # An older table (no family column) of shipped drawers: the families of the shipped objects.
    old = tmp_path / "old.csv"
    old.write_text("object,split,episodes,successes,checkpoint,clouds,task,variant\n"
                   "drawer_30000,train,4,4,c0,presampled,pull_drawer,rl\n"
                   "drawer_with_door_30001,train,4,1,c0,presampled,pull_drawer,rl\n")
    eval_cmd.main(["--from-tables", str(old), "--splits", "train", "--out", str(tmp_path / "o")])
    text = (tmp_path / "o" / "families.md").read_text()
    assert "| pull_drawer | rl | drawer | 1 | 1 | 100.0 (n=1) |" in text
    assert "| pull_drawer | rl | drawer_with_door | 1 | 1 | 25.0 (n=1) |" in text
    fam.update(b0="drawer")  # one family: no table
    eval_cmd.main(["--checkpoint", "rl_s0", "--splits", "train", "--out", str(tmp_path / "one")])
    assert not (tmp_path / "one" / "families.md").exists()


def test_eval_refuses_to_pool_what_is_not_independent_or_alike(tmp_path, monkeypatch, capsys):
    """Seeds of one method pool only when they are distinct runs evaluated alike: two checkpoints of
    one seed, or one method on two kinds of clouds, are refused by name; the table's clouds and maps
    columns are each method's own; a method on other clouds than the baseline is not compared."""
    import eval as eval_cmd

    from warp_afford.metrics import ObjectSuccess

    how = {"ours_s0": ("raycast", "canonical"), "ours_s0_late": ("raycast", "canonical"),
           "ours_s1": ("presampled", "canonical"), "ours_s2": ("raycast", "canonical"),
           "rl_s0": ("raycast", "none"), "rl_s1": ("raycast", "none"), "no_mpo_s0": ("presampled", "canonical")}

    def fake(path, split, *a, **k):
        variant, seed = path.rsplit("_s", 1)
        clouds, maps = how[path]
        return [ObjectSuccess(0, split, 4, 2)], {"task": "pull_drawer", "variant": variant, "seed": int(seed[0]),
                                                 "eval_cloud_mode": clouds, "eval_maps": maps}

    monkeypatch.setattr(eval_cmd, "evaluate_checkpoint", fake)
    with pytest.raises(SystemExit, match="ours_s0_late and ours_s0 are both pull_drawer/ours seed 0"):
        eval_cmd.main(["--checkpoint", "ours_s0", "ours_s0_late", "--out", str(tmp_path / "a")])
    with pytest.raises(SystemExit, match="pull_drawer/ours: checkpoints evaluated with different clouds/maps"):
        eval_cmd.main(["--checkpoint", "ours_s0", "ours_s1", "--out", str(tmp_path / "b")])
    rows = eval_cmd.main(["--checkpoint", "ours_s0", "ours_s2", "rl_s0", "rl_s1", "no_mpo_s0", "--out", str(tmp_path / "c")])
    by = {r["method"]: r for r in rows}
    assert (by["ours"]["clouds"], by["ours"]["maps"], by["ours"]["seeds"]) == ("raycast", "canonical", 2)
    assert (by["rl"]["clouds"], by["rl"]["maps"]) == ("raycast", "none")
    assert by["no_mpo"]["clouds"] == "presampled"
    assert "pull_drawer/no_mpo is not compared with rl: evaluated on presampled clouds" in capsys.readouterr().out
    comparison = (tmp_path / "c" / "comparison.csv").read_text()
    assert ",ours," in comparison and "no_mpo" not in comparison
    # sampled actions: a column of their own, never pooled with or compared against mean-action evaluations
    sampled = {"two_stage_s0": "sample", "ours_s0": "sample"}

    def fake_actions(path, split, *a, **k):
        rows, info = fake(path, split)
        return rows, dict(info, eval_actions=sampled.get(path, "mean"))

    monkeypatch.setattr(eval_cmd, "evaluate_checkpoint", fake_actions)
    with pytest.raises(SystemExit, match="pull_drawer/ours: checkpoints evaluated with different clouds/maps/set/actions"):
        eval_cmd.main(["--checkpoint", "ours_s0", "ours_s2", "--out", str(tmp_path / "d")])
    how["two_stage_s0"] = ("raycast", "canonical")
    rows = eval_cmd.main(["--checkpoint", "ours_s2", "two_stage_s0", "rl_s0", "rl_s1", "--out", str(tmp_path / "e")])
    by = {r["method"]: r for r in rows}
    assert (by["two_stage"]["actions"], by["ours"]["actions"], by["rl"]["actions"]) == ("sample", "mean", "mean")
    assert "pull_drawer/two_stage is not compared with rl: evaluated on raycast clouds with --set (none) and " \
           "sample actions" in capsys.readouterr().out
    comparison = (tmp_path / "e" / "comparison.csv").read_text()
    assert ",ours," in comparison and "two_stage" not in comparison


def test_ppo_reports_the_kl_the_schedule_sees_and_the_act_update_mismatch(tmp_path):
    """AffordPPO.update returns ``kl_start`` (the first mini-batch's KL, before any optimiser step) and
    ``kl_mean`` (over every mini-batch): with the same forward pass for acting and updating (CPU)
    ``kl_start`` is 0 and the steps that follow move the policy; when the stored action means are off
    by 0.1 in every dimension (std 1), ``kl_start`` is the Gaussian KL of that shift, 11 x 0.1^2 / 2."""
    r = make_runner(tmp_path, "--task", "close_door", "--variant", "rl", "--steps-per-env", "4")
    alg = r.alg

    collect_rollout(r)
    out = alg.update()
    assert out["kl_start"] < 1e-9 < out["kl_mean"]
    assert alg._kls is None  # nothing recorded outside an update
    collect_rollout(r)
    st = alg.storage
    mean, std = st.distribution_params
    assert mean.shape[-1] == std.shape[-1] == 11
    st.distribution_params = (mean + 0.1, std)
    out = alg.update()
    # KL(N(mu + 0.1, s) || N(mu, s)) summed over the 11 actions, averaged over the first mini-batch (one std for all)
    want = float(((0.1 / std) ** 2 / 2).sum(-1).mean())
    assert 0.05 < want < 0.06 and abs(out["kl_start"] - want) < 0.02 * want, (out["kl_start"], want)


def test_broken_transitions_never_train(tmp_path):
    """A broken env's transition (reset, reported as a time-out with reward 0) ends its trajectory
    at s_t with V(s_t): zero advantage, return V(s_t); it is left out of the advantage
    normalisation and of every mini-batch; its episode is not counted as finished."""
    r = make_runner(tmp_path, "--task", "close_door", "--variant", "rl", "--steps-per-env", "6")
    env, alg = r.env, r.alg
    assert type(alg).__name__ == "AffordPPO"
    T, E = 6, env.num_envs
    obs = env.get_observations()
    with torch.inference_mode():
        for t in range(T):
            actions = alg.act(obs)
            if t == 2:
                env._qd[1, 2] = float("nan")  # env 1's physics breaks in this step
            obs, rew, dones, extras = env.step(actions)
            assert extras["broken"].tolist() == [False, t == 2]
            alg.process_env_step(obs, rew, dones, extras)
        alg.compute_returns(obs)
    st = alg.storage
    assert alg.num_invalid_last == 1 and bool(alg.invalid[2, 1, 0]) and int(alg.invalid.sum()) == 1
    assert torch.equal(st.rewards[2, 1], st.values[2, 1])  # the trajectory ends at s_t with its own value
    torch.testing.assert_close(st.returns[2, 1], st.values[2, 1])
    # the step before it bootstraps from V(s_t) (a truncation), not from the broken transition
    raw1 = st.returns[1, 1] - st.values[1, 1]
    torch.testing.assert_close(raw1, st.rewards[1, 1] + alg.gamma * st.values[2, 1] - st.values[1, 1])
    valid = st.advantages[~alg.invalid]
    assert torch.isnan(st.advantages[2, 1]).all() and not torch.isnan(valid).any()
    assert abs(float(valid.mean())) < 1e-5 and abs(float(valid.std()) - 1.0) < 1e-4  # normalised over valid only
    rows = []
    forward = alg.actor.forward

    def spy(obs, *a, **k):
        rows.append(obs.batch_size[0])
        return forward(obs, *a, **k)

    alg.actor.forward = spy
    start = _update_state(r)
    losses = alg.update()
    del alg.actor.forward
    epochs = alg.num_learning_epochs
    assert sum(rows) == epochs * (T * E - 1), rows  # every valid transition once per epoch, the broken one never
    assert all(torch.isfinite(torch.tensor(float(v))) for v in losses.values())
    assert "mini_batch_generator" not in vars(st)  # the filter was for that update only
    # --sync-free-update drops the same rows and ends at the same weights (bit for bit on the CPU)
    after = _update_state(r)
    _restore_update_state(r, start)
    alg._has_invalid, alg.sync_free, seen = True, True, list(rows)
    rows.clear()
    alg.actor.forward = spy
    assert alg.update() == losses and rows == seen
    del alg.actor.forward
    now = _update_state(r)
    assert all(torch.equal(after["actor"][k], now["actor"][k]) for k in after["actor"])
    assert "mini_batch_generator" not in vars(st)


def test_broken_episode_is_not_a_finished_episode(tmp_path):
    from warp_afford.runner import _finished

    dones = torch.tensor([1, 1, 0])
    ex = {"broken": torch.tensor([False, True, False])}
    assert _finished(dones, ex).tolist() == [True, False, False] and _finished(dones, {}).tolist() == [True, True, False]
    r = make_runner(tmp_path, "--task", "close_door", "--variant", "ours")
    env = r.env
    env.reset_log_window()
    env._qd[0, 2] = float("nan")
    _, _, dones, extras = env.step(torch.zeros(env.num_envs, env.num_actions))
    assert bool(dones[0]) and bool(extras["broken"][0])
    assert float(extras["log"]["nonfinite_resets"]) == 1.0  # counted in this step's log, not the next one's
    assert float(env._done_window) == 0.0  # the broken episode is not in the success window


def test_run_cli_shortens_only_the_projects_own_input_errors(capsys, monkeypatch):
    import fractions

    from warp_afford import make_env
    from warp_afford.cli import run_cli

    monkeypatch.delenv("WARP_AFFORD_TRACEBACK", raising=False)
    with pytest.raises(SystemExit) as e:
        run_cli(lambda: make_env("open_drawer", 1, device="cpu"))
    assert e.value.code == 2 and "error: Unknown task 'open_drawer'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="Invalid literal for Fraction"):  # raised in a library: a bug, traceback kept
        run_cli(lambda: fractions.Fraction("x"))
    with pytest.raises(SystemExit) as e:  # a missing file stays one line, wherever it was raised
        run_cli(lambda: open("/nonexistent/warp_afford_file"))
    assert e.value.code == 2 and "/nonexistent/warp_afford_file" in capsys.readouterr().err
    monkeypatch.setenv("WARP_AFFORD_TRACEBACK", "1")
    with pytest.raises(ValueError, match="Unknown task"):
        run_cli(lambda: make_env("open_drawer", 1, device="cpu"))


def test_commands_print_input_errors_as_one_line(tmp_path):
    """A bad input to a train/ command is one line on stderr naming it (exit status 2), not a traceback."""
    import subprocess
    import sys

    root = os.path.join(os.path.dirname(__file__), "..")
    for script, argv, want in (
        ("run.py", ["--task", "open_drawer", "--device", "cpu"], "run.py: error: Unknown task 'open_drawer'"),
        ("eval.py", ["--checkpoint", str(tmp_path / "nope.pt"), "--device", "cpu"],
         f"eval.py: error: checkpoint not found: {tmp_path / 'nope.pt'}"),
    ):
        proc = subprocess.run([sys.executable, os.path.join(root, "train", script), *argv], capture_output=True,
                              text=True, timeout=300, cwd=str(tmp_path))
        assert proc.returncode == 2, proc.stderr[-2000:]
        lines = [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("Warp ")]
        assert lines[-1].startswith(want) and "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_pack_runs_carries_a_run_that_resumes_exactly(tmp_path):
    """train/pack_runs.py: a run packed into small parts and unpacked elsewhere resumes exactly as
    from its own checkpoint; missing parts and empty dirs are refused by name."""
    import pack_runs

    a = make_runner(tmp_path / "runs" / "pd_ours_s0", "--task", "pull_drawer")
    a.learn(1)
    (tmp_path / "runs" / "pd_ours_s0" / "run_info.json").write_text('{"task": "pull_drawer"}')  # run.py writes it
    parts = pack_runs.save(str(tmp_path / "runs"), str(tmp_path / "parts"), part_mib=0.5)
    assert len(parts) > 2 and all(os.path.getsize(p) <= 0.5 * 2**20 for p in parts)
    assert pack_runs.load(str(tmp_path / "parts"), str(tmp_path / "back")) == ["pd_ours_s0"]
    orig = torch.load(tmp_path / "runs" / "pd_ours_s0" / "latest.pt", weights_only=False)
    back = torch.load(tmp_path / "back" / "pd_ours_s0" / "latest.pt", weights_only=False)
    assert back["ranks"] is None and orig["ranks"] is not None and back["iter"] == orig["iter"] == 1
    assert (tmp_path / "back" / "pd_ours_s0" / "run_info.json").read_text() == '{"task": "pull_drawer"}'
    assert glob.glob(str(tmp_path / "back" / "pd_ours_s0" / "events.out.tfevents.*"))

    a.learn(1)  # the uninterrupted run
    b = make_runner(tmp_path / "b", "--task", "pull_drawer")
    b.load(str(tmp_path / "back" / "pd_ours_s0" / "latest.pt"))
    b.learn(1)
    full, resumed = params(a), params(b)
    for k in full:
        torch.testing.assert_close(resumed[k], full[k], rtol=0, atol=0, msg=k)
    torch.testing.assert_close(b.loop.buffer.state_dict()["positions"], a.loop.buffer.state_dict()["positions"],
                               rtol=0, atol=0)

    os.remove(parts[-1])  # the last part lost: the archive is cut short
    with pytest.raises(SystemExit, match="do not form a whole archive"):
        pack_runs.load(str(tmp_path / "parts"), str(tmp_path / "back2"))
    os.remove(parts[1])
    with pytest.raises(SystemExit, match="parts missing .*runs.part01"):
        pack_runs.load(str(tmp_path / "parts"), str(tmp_path / "back2"))
    with pytest.raises(SystemExit, match="no run with a latest.pt under"):
        pack_runs.save(str(tmp_path / "parts"), str(tmp_path / "p2"))


def test_probe_kl_measures_one_update_from_the_same_start(rl_checkpoint, capsys):
    """train/probe_kl.py runs each setting's update from the checkpoint's weights on one rollout: a
    rate of 0 moves nothing (KL exactly 0), the same setting twice gives the same KL (weights,
    optimiser and storage restored, same mini-batch order), a larger rate moves the policy further,
    and the adaptive row starts from the checkpoint's rate. Bad lists name the bad value."""
    import probe_kl

    res = probe_kl.main(["--checkpoint", rl_checkpoint, "--replicas", "1", "--warmup", "1",
                         "--lrs", "0,1e-4,1e-4,1e-2", "--value-coefs", "2"])
    rows = res[0]["rows"]
    assert [r["name"] for r in rows] == ["adaptive", "fixed lr=0 vc=2", "fixed lr=0.0001 vc=2", "fixed lr=0.0001 vc=2",
                                         "fixed lr=0.01 vc=2"]
    assert rows[0]["lr"] == res[0]["checkpoint_lr"] and rows[0]["kl_start"] == 0.0
    assert rows[1]["kl_mean"] < 1e-12 and rows[1]["dmu_mean"] < 1e-6  # float rounding of another batch size only
    assert rows[2]["kl_mean"] == rows[3]["kl_mean"] > 0.0
    assert rows[4]["kl_mean"] > 10 * rows[2]["kl_mean"]
    assert rows[2]["samples"] == res[0]["num_envs"] * 4  # every sample of the 4-step rollout
    steps = 2 * 2  # CPU: 2 epochs x 2 mini-batches
    assert all(len(r["minibatch_lr"]) == steps for r in rows)
    assert rows[4]["minibatch_lr"] == [pytest.approx(1e-2)] * steps  # fixed: every step at its rate
    kls = rows[0]["minibatch_kl"]
    assert kls[0] < 1e-9 < kls[-1]  # adaptive: the first decision sees the rollout's own weights
    assert "| fixed lr=0.01 vc=2 |" in capsys.readouterr().out
    assert res[0]["value_norm_converted"] is False and res[0]["start"]["value_normalized"] is False
    conv = probe_kl.main(["--checkpoint", rl_checkpoint, "--replicas", "1", "--warmup", "1", "--lrs", "1e-4",
                          "--value-coefs", "2", "--value-norm"])[0]  # as if resumed with --value-norm
    assert conv["value_norm_converted"] is True and conv["start"]["value_normalized"] is True
    with pytest.raises(SystemExit, match="'x' is not a number"):
        probe_kl.parse_floats("1e-5,x", "--lrs")
    with pytest.raises(SystemExit, match="'-1' must be a finite number >= 0"):
        probe_kl.parse_floats("-1", "--value-coefs")


def resumed_args(checkpoint, *extra):
    """``train/run.py --resume checkpoint --device cpu *extra`` parsed and checked (the run's settings applied)."""
    import run

    args = run.parse_args(["--resume", str(checkpoint), "--device", "cpu", *extra])
    run.check_args(args)
    return args


def _step_lrs(runner, updates: int) -> list[float]:
    """The learning rates the optimiser stepped with over ``updates`` rollouts + PPO updates of a
    schedule that always sees too large a KL (desired_kl 1e-12): the rate falls 1.5x per mini-batch."""
    alg = runner.alg
    alg.desired_kl = 1e-12
    seen: list[float] = []
    alg.optimizer.register_step_pre_hook(lambda opt, a, k: seen.append(opt.param_groups[0]["lr"]))  # after AffordPPO's
    for _ in range(updates):
        collect_rollout(runner)
        alg.update()
    return seen


def test_lr_min_lowers_the_schedules_floor_and_resumes_with_it(tmp_path):
    """``--lr-min`` lets the adaptive schedule step below rsl-rl's hard-coded 1e-5 and stop at the
    given floor; without it the floor stays rsl-rl's (and no optimiser hooks are added). The rate
    logged and checkpointed is the one the optimiser stepped with, a resumed run continues from it,
    and a resume keeps the run's floor unless --lr-min is given. Bad floors are refused by name."""
    import run

    plain = make_runner(tmp_path / "plain", "--task", "close_door", "--variant", "rl")
    assert plain.alg.lr_scale == 1.0 and not plain.alg.optimizer._optimizer_step_pre_hooks
    lrs = _step_lrs(plain, 8)  # 8 updates x 2 mini-batches: 3e-4 / 1.5^k reaches 1e-5
    assert min(lrs) == pytest.approx(1e-5) and lrs[-1] == pytest.approx(1e-5)

    low = make_runner(tmp_path / "low", "--task", "close_door", "--variant", "rl", "--lr-min", "1e-6")
    assert low.alg.step_learning_rate == pytest.approx(3e-4) and low.alg.lr_scale == pytest.approx(0.1)
    lrs = _step_lrs(low, 8)
    assert 1e-4 < lrs[0] <= 3e-4  # the first step starts from the start rate (at most one 1.5x cut before it)
    assert min(lrs) == pytest.approx(1e-6) and lrs[-1] == pytest.approx(1e-6)
    assert all(b <= a * (1 + 1e-9) for a, b in zip(lrs, lrs[1:]))  # only ever lowered here
    assert sum(1e-6 * 1.01 < x < 1e-5 * 0.99 for x in lrs) >= 3  # rates between the two floors were used
    assert low.alg.optimizer.param_groups[0]["lr"] == pytest.approx(low.alg.learning_rate)  # between steps: unscaled

    low.save(str(tmp_path / "low" / "model_x.pt"))
    ck = torch.load(tmp_path / "low" / "latest.pt", weights_only=False)
    assert ck["learning_rate"] == pytest.approx(1e-6) and ck["run_info"]["lr_min"] == pytest.approx(1e-6)
    again = make_runner(tmp_path / "again", "--task", "close_door", "--variant", "rl", "--lr-min", "1e-6")
    again.load(str(tmp_path / "low" / "latest.pt"))
    assert again.alg.step_learning_rate == pytest.approx(1e-6)
    assert _step_lrs(again, 1)[0] == pytest.approx(1e-6)  # it steps on from the run's rate
    to_plain = make_runner(tmp_path / "to_plain", "--task", "close_door", "--variant", "rl")
    to_plain.load(str(tmp_path / "low" / "latest.pt"))
    assert to_plain.alg.step_learning_rate == pytest.approx(1e-6)  # rsl-rl's floor applies from its next change

    assert resumed_args(tmp_path / "low" / "latest.pt").lr_min == pytest.approx(1e-6)  # kept from the run
    args = resumed_args(tmp_path / "low" / "latest.pt", "--lr-min", "3e-6")
    assert args.lr_min == pytest.approx(3e-6)  # given: the floor changes from here on
    for bad in ("0", "-1e-6", "1e-3", "nan"):
        with pytest.raises(SystemExit, match=r"--lr-min \S+: give a rate > 0 and at most the initial learning rate"):
            run.runner_cfg(args_for(tmp_path, f"--lr-min={bad}"), 2, True)


def test_bounds_loss_adds_its_gradient_to_the_means_and_pulls_them_inside(tmp_path, capsys):
    """``--bounds-loss-coef C``: in an update, the tensor hook on the action means gives the actor's
    parameters the gradient of (PPO loss + C * mean_b sum_a relu(|mu| - 1.1)^2), checked against that
    loss written out; updates with it bring means pushed beyond the clip back further than updates
    without it from the same state; every update logs the share of |mu| > 1 and the bounds loss
    (0 and nothing added when C = 0); run_info records C, a resume keeps it, a negative one is refused."""
    import copy

    import run

    from warp_afford.ppo import BOUNDS_SOFT

    r = make_runner(tmp_path / "b", "--task", "close_door", "--variant", "rl", "--bounds-loss-coef", "0.5")
    alg = r.alg
    assert alg.bounds_loss_coef == 0.5
    head = [m for m in alg.actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        head.bias[:3] += 3.0  # three means far beyond the clip, others near 0
    collect_rollout(r)
    batch = next(iter(alg.storage.mini_batch_generator(alg.num_mini_batches, 1)))
    params = [p for p in alg.actor.parameters() if p.requires_grad]

    def grads(hooked: bool):
        alg._bounds = [] if hooked else None
        try:
            alg.actor(batch.observations.clone(), stochastic_output=True)  # a new tensor: no reuse of the encoder's last output
            logp = alg.actor.get_output_log_prob(batch.actions)
            mu = alg.actor.output_mean
            loss = -(logp * batch.advantages.squeeze(-1)).mean()  # any loss of the log-probs
            if not hooked:
                over, under = (mu - BOUNDS_SOFT).clamp_min(0), (-mu - BOUNDS_SOFT).clamp_min(0)
                loss = loss + 0.5 * (over.square() + under.square()).sum(-1).mean()
            g = torch.autograd.grad(loss, params, allow_unused=True)
        finally:
            alg._bounds = None
        return [torch.zeros_like(p) if x is None else x for p, x in zip(params, g)], mu.detach()

    g_hook, mu = grads(True)
    g_ref, _ = grads(False)
    assert float((mu.abs() > 1).float().mean()) > 0.2
    for a, b in zip(g_hook, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)

    state = copy.deepcopy(alg.actor.state_dict()), copy.deepcopy(alg.optimizer.state_dict()), copy.deepcopy(alg.storage)
    torch.manual_seed(1)
    out = alg.update()
    assert out["mu_beyond_clip"] > 0.2 and out["bounds"] > 0
    pulled = float(head.bias[:3].detach().mean())
    alg.actor.load_state_dict(state[0])
    alg.optimizer.load_state_dict(state[1])
    alg.storage = state[2]
    alg.bounds_loss_coef = 0.0  # the same update without the term
    torch.manual_seed(1)
    plain = alg.update()
    assert plain["mu_beyond_clip"] > 0.2 and 0 < out["bounds"] < plain["bounds"]  # mean over the update's mini-batches
    assert pulled < float(head.bias[:3].detach().mean())  # the bounds loss pulled the saturated means back further
    r.save(str(tmp_path / "b" / "model_x.pt"))
    ck = torch.load(tmp_path / "b" / "latest.pt", weights_only=False)
    assert ck["run_info"]["bounds_loss_coef"] == 0.5 and ck["train_cfg"]["algorithm"]["bounds_loss_coef"] == 0.5
    assert resumed_args(tmp_path / "b" / "latest.pt").bounds_loss_coef == 0.5  # kept from the run
    assert resumed_args(tmp_path / "b" / "latest.pt", "--bounds-loss-coef", "0").bounds_loss_coef == 0.0
    off = run.runner_cfg(args_for(tmp_path, "--bounds-loss-coef", "0"), 2, True)[0]
    assert "bounds_loss_coef" not in off["algorithm"]  # 0: the reference's loss, the config as before the flag
    with pytest.raises(SystemExit, match=r"--bounds-loss-coef -1: give a coefficient >= 0"):
        run.runner_cfg(args_for(tmp_path, "--bounds-loss-coef", "-1"), 2, True)


def test_log_std_lr_steps_the_std_at_its_own_rate_and_resumes_across_groupings(tmp_path):
    """``--log-std-lr R``: the actor's std parameter is an optimiser group of its own whose every step
    uses R while the KL schedule moves the other group's rate; Adam's first step moves every std
    component by R (|m / sqrt(v)| = 1) and every other parameter by at most the schedule's rate.
    run_info records R and a resume keeps it; a checkpoint of either grouping loads into the other
    with each parameter's Adam state where it belongs; bad rates are refused."""
    import copy

    import run

    r = make_runner(tmp_path / "s", "--task", "close_door", "--variant", "rl", "--log-std-lr", "0.01")
    alg = r.alg
    std = alg.actor.distribution.log_std_param
    groups = alg.optimizer.param_groups
    assert len(groups) == 2 and groups[1]["params"] == [std] and groups[1]["fixed_lr"]
    assert all(q is not std for q in groups[0]["params"])
    seen, first = [], {}

    def before(opt, a, k):
        if not first:
            first["std"], first["w"] = std.detach().clone(), alg.actor.mlp[0].weight.detach().clone()

    def after(opt, a, k):
        seen.append((opt.param_groups[0]["lr"], opt.param_groups[1]["lr"]))
        if "moved" not in first:
            first["moved"] = ((std.detach() - first["std"]).abs(), (alg.actor.mlp[0].weight.detach() - first["w"]).abs(),
                              opt.param_groups[0]["lr"])

    h1, h2 = alg.optimizer.register_step_pre_hook(before), alg.optimizer.register_step_post_hook(after)
    collect_rollout(r)
    alg.update()
    h1.remove(), h2.remove()
    assert len(seen) == alg.num_learning_epochs * alg.num_mini_batches
    assert all(b == 0.01 for _, b in seen) and len({a for a, _ in seen}) > 1  # fixed vs the schedule's
    d_std, d_w, lr0 = first["moved"]
    torch.testing.assert_close(d_std, torch.full_like(d_std, 0.01), rtol=1e-3, atol=0)
    assert float(d_w.max()) <= lr0 * 1.001 < 0.01
    r.save(str(tmp_path / "s" / "model_x.pt"))
    ck = torch.load(tmp_path / "s" / "latest.pt", weights_only=False)
    assert ck["run_info"]["log_std_lr"] == 0.01 and ck["train_cfg"]["algorithm"]["log_std_lr"] == 0.01
    assert len(ck["optimizer_state_dict"]["param_groups"]) == 2
    assert resumed_args(tmp_path / "s" / "latest.pt").log_std_lr == 0.01  # kept from the run
    assert resumed_args(tmp_path / "s" / "latest.pt", "--log-std-lr", "0").log_std_lr == 0.0
    # the Adam state of each parameter, by identity, across the two groupings
    def moments(a):
        return {id(q): a.optimizer.state[q]["exp_avg"].clone() for g in a.optimizer.param_groups for q in g["params"]
                if q in a.optimizer.state}

    def named(a):
        ids = {id(q): n for n, q in list(a.actor.named_parameters()) + list(a.critic.named_parameters())}
        return {ids[k]: v for k, v in moments(a).items()}

    want = named(alg)
    plain = make_runner(tmp_path / "p", "--task", "close_door", "--variant", "rl")
    assert len(plain.alg.optimizer.param_groups) == 1
    plain.alg.load(copy.deepcopy(ck), None, True)  # two groups into one
    got = named(plain.alg)
    assert got.keys() == want.keys() and all(torch.equal(got[n], want[n]) for n in want)
    assert "fixed_lr" not in plain.alg.optimizer.param_groups[0]
    plain.save(str(tmp_path / "p" / "model_x.pt"))
    one = torch.load(tmp_path / "p" / "latest.pt", weights_only=False)
    again = make_runner(tmp_path / "a", "--task", "close_door", "--variant", "rl", "--log-std-lr", "0.02")
    again.alg.load(one, None, True)  # one group into two
    back = named(again.alg)
    assert back.keys() == want.keys() and all(torch.equal(back[n], want[n]) for n in want)
    assert again.alg.optimizer.param_groups[1]["lr"] == 0.02
    off = run.runner_cfg(args_for(tmp_path, "--log-std-lr", "0"), 2, True)[0]
    assert "log_std_lr" not in off["algorithm"]  # 0: the schedule's rate, the config as before the flag
    with pytest.raises(SystemExit, match=r"--log-std-lr -1: give a rate > 0"):
        run.runner_cfg(args_for(tmp_path, "--log-std-lr", "-1"), 2, True)


def test_lr_max_caps_the_schedule_without_winding_up_and_resumes_with_it(tmp_path):
    """``--lr-max`` caps the rate on its own: a schedule that always sees too small a KL climbs x 1.5
    per mini-batch only up to the ceiling and stays there; once the KL is too large it comes down
    from the ceiling at the first / 1.5 (its state never went above it). ``--lr-min X --lr-max X``
    fixes the rate; an initial rate above the ceiling starts at it. run_info records it, a resume
    keeps it unless given, and a ceiling below the floor is refused by name."""
    import run

    from warp_afford.ppo import AffordPPO

    r = make_runner(tmp_path / "cap", "--task", "close_door", "--variant", "rl", "--lr-max", "5e-4")
    alg = r.alg
    assert alg.lr_max == pytest.approx(5e-4) and alg.step_learning_rate == pytest.approx(3e-4)
    seen: list[float] = []
    alg.optimizer.register_step_pre_hook(lambda opt, a, k: seen.append(opt.param_groups[0]["lr"]))  # after AffordPPO's
    alg.desired_kl = 1e12  # every KL is too small: x 1.5 per mini-batch
    for _ in range(3):
        collect_rollout(r)
        alg.update()
    # the first mini-batch's KL is 0 (rsl-rl raises only on a KL > 0), then 3e-4 x 1.5, then capped
    assert seen[:2] == pytest.approx([3e-4, 4.5e-4]) and all(x == pytest.approx(5e-4) for x in seen[2:])
    assert alg.step_learning_rate == pytest.approx(5e-4)
    seen.clear()
    alg.desired_kl = 1e-12  # every KL is too large
    collect_rollout(r)
    alg.update()
    below = [x for x in seen if x < 5e-4 * 0.999]
    assert below[0] == pytest.approx(5e-4 / 1.5) and max(seen) <= 5e-4 * (1 + 1e-9)  # no wind-up above 5e-4
    r.save(str(tmp_path / "cap" / "model_x.pt"))
    ck = torch.load(tmp_path / "cap" / "latest.pt", weights_only=False)
    assert ck["run_info"]["lr_max"] == pytest.approx(5e-4)
    assert resumed_args(tmp_path / "cap" / "latest.pt").lr_max == pytest.approx(5e-4)  # kept from the run
    args = resumed_args(tmp_path / "cap" / "latest.pt", "--lr-max", "2e-4")
    assert args.lr_max == pytest.approx(2e-4)  # given: the ceiling changes from here on

    fixed = make_runner(tmp_path / "fixed", "--task", "close_door", "--variant", "rl", "--lr-min", "1e-4",
                        "--lr-max", "1e-4")
    assert fixed.alg.step_learning_rate == pytest.approx(1e-4)  # 3e-4 starts at the ceiling
    lrs = _step_lrs(fixed, 2)  # too large a KL: the schedule would cut, the floor holds it
    fixed.alg.desired_kl = 1e12
    seen = []
    fixed.alg.optimizer.register_step_pre_hook(lambda opt, a, k: seen.append(opt.param_groups[0]["lr"]))
    collect_rollout(fixed)
    fixed.alg.update()  # too small a KL: the schedule would raise it, the ceiling holds it
    assert lrs and seen and all(x == pytest.approx(1e-4) for x in lrs + seen)
    plain = make_runner(tmp_path / "plain", "--task", "close_door", "--variant", "rl")
    assert plain.alg.lr_max == pytest.approx(1e-2) and not plain.alg.optimizer._optimizer_step_pre_hooks
    plain.save(str(tmp_path / "plain" / "model_x.pt"))
    assert torch.load(tmp_path / "plain" / "latest.pt", weights_only=False)["run_info"]["lr_max"] is None
    for bad, floor in (("5e-06", "1e-05"), ("nan", "1e-05")):
        with pytest.raises(SystemExit, match=rf"--lr-max {bad}: give a rate at least the schedule's floor {floor}"):
            run.runner_cfg(args_for(tmp_path, f"--lr-max={bad}"), 2, True)
    with pytest.raises(SystemExit, match=r"--lr-max 5e-05: give a rate at least the schedule's floor 0.0001"):
        run.runner_cfg(args_for(tmp_path, "--lr-min=1e-4", "--lr-max=5e-5"), 2, True)
    with pytest.raises(ValueError, match=r"learning_rate_max=1e-06: give a rate >= the schedule's floor"):
        AffordPPO(r.alg.actor, r.alg.critic, r.alg.storage, learning_rate_max=1e-6, device="cpu")


def test_kl_schedule_update_keeps_one_rate_per_update_and_adapts_it_once(tmp_path):
    """``--kl-schedule update``: every optimiser step of an update uses the same rate, and the rate
    changes once after it by the rsl-rl rule on the update's KL (too large: / 1.5 down to the floor;
    too small: x 1.5), which ``kl_mean`` reports (no ``kl_start``); the setting is in run_info, and a
    resume keeps it unless given."""
    import run

    r = make_runner(tmp_path / "u", "--task", "close_door", "--variant", "rl", "--kl-schedule", "update")
    alg = r.alg
    assert alg.kl_schedule == "update" and alg.schedule == "per_update"
    seen: list[float] = []
    alg.optimizer.register_step_pre_hook(lambda opt, a, k: seen.append(opt.param_groups[0]["lr"]))

    def one_update():
        collect_rollout(r)
        seen.clear()
        return alg.update()

    alg.desired_kl = 1e-12  # every update's KL is too large
    rates = [alg.step_learning_rate]
    for _ in range(10):
        out = one_update()
        assert len(seen) == 4 and all(x == seen[0] for x in seen) and seen[0] == pytest.approx(rates[-1])
        assert out["kl_mean"] > 0 and "kl_start" not in out
        rates.append(alg.step_learning_rate)
    assert rates[1] == pytest.approx(3e-4 / 1.5) and rates[-1] == pytest.approx(1e-5)  # 3e-4 / 1.5^9 < 1e-5
    alg.desired_kl = 1e3  # far too small
    one_update()
    assert alg.step_learning_rate == pytest.approx(1.5e-5)

    r.save(str(tmp_path / "u" / "model_x.pt"))
    ck = torch.load(tmp_path / "u" / "latest.pt", weights_only=False)
    assert ck["run_info"]["kl_schedule"] == "update" and ck["train_cfg"]["algorithm"]["kl_schedule"] == "update"
    args = run.parse_args(["--resume", str(tmp_path / "u" / "latest.pt"), "--device", "cpu"])
    run.check_args(args)
    assert args.kl_schedule == "update"
    args = run.parse_args(["--resume", str(tmp_path / "u" / "latest.pt"), "--device", "cpu", "--kl-schedule", "minibatch"])
    run.check_args(args)
    assert args.kl_schedule == "minibatch"
    plain = make_runner(tmp_path / "p", "--task", "close_door", "--variant", "rl")
    assert plain.alg.kl_schedule == "minibatch" and plain.alg.schedule == "adaptive"
    from warp_afford.ppo import AffordPPO

    with pytest.raises(ValueError, match="kl_schedule='epoch': use one of minibatch, update"):
        AffordPPO(alg.actor, alg.critic, alg.storage, kl_schedule="epoch")


def test_curves_schedule_stats_count_the_updates_that_end_at_the_floor(tmp_path, capsys):
    """curves.py's schedule line: the share of updates whose logged rate is the floor (the run's
    lr_min from run_info.json, else 1e-5) and the median kl_mean at / above it, and kl_start's median."""
    import json
    import sys

    from torch.utils.tensorboard import SummaryWriter

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "train"))
    import curves

    def run(name, lrs, kls, lr_min=None):
        d = tmp_path / name
        w = SummaryWriter(str(d))
        for i, (lr, kl) in enumerate(zip(lrs, kls)):
            w.add_scalar("Loss/learning_rate", lr, i)
            w.add_scalar("Loss/kl_mean", kl, i)
            w.add_scalar("Loss/kl_start", 1e-6 * (i + 1), i)
        w.close()
        if lr_min is not None:
            (d / "run_info.json").write_text(json.dumps({"lr_min": lr_min}))
        return str(d)

    a = run("a", [1e-5, 1e-5, 3e-5, 1e-4], [0.02, 0.016, 0.008, 0.006])
    b = run("b", [1e-5, 1e-6, 1e-6], [0.01, 0.03, 0.02], lr_min=1e-6)  # its floor is 1e-6: 1e-5 is above it
    out = tmp_path / "c.csv"
    stats = tmp_path / "s.csv"
    curves.main([a, b, "--out", str(out), "--stats-out", str(stats)])
    printed = capsys.readouterr().out
    assert "a: schedule: 50% of 4 updates ended at the floor; median kl_mean 0.0180 there, 0.0070 above" in printed
    assert "b: schedule: 67% of 3 updates ended at the floor; median kl_mean 0.0250 there, 0.0100 above" in printed
    rows = stats.read_text().splitlines()
    assert rows[0] == "run,updates,floor_share,kl_mean_at_floor,kl_mean_above_floor,kl_start" and rows[1].startswith("a,4,0.5,")
    assert curves.schedule_stats({"Loss/learning_rate": {0: 1e-4}}) is None  # no KL logged: no line


def test_value_normalizer_matches_numpy_over_batches():
    """The normaliser's cumulative mean / variance equal NumPy's over every batch merged so far (one
    value, an empty batch, a constant batch included); normalize and denormalize are inverses; the
    std never falls below its floor."""
    import numpy as np

    from warp_afford.models.value_norm import ValueNormalizer

    vn = ValueNormalizer()
    assert float(vn.count) == 0 and float(vn.std) == pytest.approx(1.0)  # identity before any data
    rng = np.random.default_rng(0)
    batches = [rng.normal(50.0, 30.0, size=(16, 3, 1)), np.array([7.5]), np.zeros(0), np.full(5, -2.0),
               rng.normal(-1.0, 0.1, size=40)]
    seen = []
    for b in batches:
        vn.update(torch.as_tensor(b, dtype=torch.float32))
        seen.append(np.asarray(b, dtype=np.float32).reshape(-1).astype(np.float64))
        allv = np.concatenate(seen)
        assert float(vn.count) == allv.size
        if allv.size:
            assert float(vn.mean) == pytest.approx(allv.mean(), rel=1e-9, abs=1e-9)
            assert float(vn.var) == pytest.approx(allv.var(), rel=1e-7, abs=1e-9)
    x = torch.linspace(-100, 300, 7).view(-1, 1)
    assert torch.allclose(vn.denormalize(vn.normalize(x)), x, atol=1e-4)
    assert torch.allclose(vn.normalize(x), ((x.double() - vn.mean) / vn.var.sqrt()).float(), atol=1e-5)
    assert vn.denormalize(torch.zeros(2, 1, dtype=torch.bfloat16)).dtype == torch.float32  # no bf16 returns
    flat = ValueNormalizer()
    flat.update(torch.full((10,), 3.0))
    assert float(flat.std) == pytest.approx(1e-2) and float(flat.mean) == pytest.approx(3.0)


def test_value_norm_trains_the_critic_on_normalised_targets_and_resumes_with_it(tmp_path):
    """``--value-norm``: the critic returns denormalised values (so GAE and the advantages keep the
    returns' scale), every rollout's returns enter the statistics, and the update's mini-batches hold
    the rollout's values normalised with the statistics they were made with and the returns with the
    updated ones (the critic's head output, ``raw``, is what the value loss sees). The statistics are
    in the checkpoint and a resume restores identical values; the setting is in run_info and a resumed
    run keeps it. The plain run has no normaliser."""
    import copy

    import run

    plain = make_runner(tmp_path / "plain", "--task", "close_door", "--variant", "rl")
    assert plain.alg.value_normalizer is None and plain.alg.critic.value_normalizer is None

    r = make_runner(tmp_path / "vn", "--task", "close_door", "--variant", "rl", "--value-norm", "cumulative")
    alg = r.alg
    vn = alg.value_normalizer
    assert vn is not None and alg.actor.value_normalizer is None
    vn.update(torch.tensor([40.0, 60.0, 80.0]))  # a scale far from the head's init, so the test can tell
    mean0, std0 = vn.mean.clone(), vn.std.clone()
    collect_rollout(r)
    st = alg.storage
    values_real, returns_real = st.values.clone(), st.returns.clone()
    obs = r.env.get_observations()
    with torch.inference_mode():
        v = alg.critic(obs)
        vn.raw = True
        h = alg.critic(obs)
        vn.raw = False
    assert torch.allclose(v, h * vn.std.float() + vn.mean.float(), atol=1e-4)  # denormalised outside updates
    assert float(values_real.mean()) == pytest.approx(60.0, abs=15.0)  # the rollout's values are on that scale
    allv = torch.cat([torch.tensor([40.0, 60.0, 80.0]), returns_real.reshape(-1)]).double()
    assert float(vn.count) == allv.numel() and float(vn.mean) == pytest.approx(float(allv.mean()), rel=1e-6)
    assert float(vn.var) == pytest.approx(float(allv.var(unbiased=False)), rel=1e-5)

    out, batches = recorded_update(alg)
    assert batches and all(raw for _, _, raw in batches) and not vn.raw
    got_v = torch.cat([b[0] for b in batches[:alg.num_mini_batches]]).reshape(-1).sort().values  # one epoch
    got_r = torch.cat([b[1] for b in batches[:alg.num_mini_batches]]).reshape(-1).sort().values
    want_v = ((values_real.double() - mean0) / std0).float().reshape(-1).sort().values
    want_r = vn.normalize(returns_real).reshape(-1).sort().values
    assert torch.allclose(got_v, want_v, atol=1e-5) and torch.allclose(got_r, want_r, atol=1e-5)
    assert out["value_target_std"] == pytest.approx(float(vn.std)) and out["value_target_mean"] == pytest.approx(float(vn.mean))

    r.save(str(tmp_path / "vn" / "model_x.pt"))
    ck = torch.load(tmp_path / "vn" / "latest.pt", weights_only=False)
    assert ck["run_info"]["value_norm"] == "cumulative" == ck["train_cfg"]["critic"]["value_normalization"]
    assert float(ck["critic_state_dict"]["value_normalizer.count"]) == float(vn.count)
    again = make_runner(tmp_path / "again", "--task", "close_door", "--variant", "rl", "--value-norm", "cumulative")
    again.load(str(tmp_path / "vn" / "latest.pt"))
    with torch.inference_mode():
        assert torch.equal(again.alg.critic(copy.deepcopy(obs)), alg.critic(obs))
    args = run.parse_args(["--resume", str(tmp_path / "vn" / "latest.pt"), "--device", "cpu"])
    run.check_args(args)
    assert args.value_norm == "cumulative"  # kept from the run
    args = run.parse_args(["--resume", str(tmp_path / "vn" / "latest.pt"), "--device", "cpu", "--value-norm", "popart"])
    with pytest.raises(SystemExit, match=r"--value-norm popart \(the run: cumulative\)"):
        run.check_args(args)
    assert r.run_info["value_norm_from"] == 0 and "value_norm_from" not in plain.run_info
    from warp_afford.models.actor_critic import PointNetModel

    with pytest.raises(ValueError, match="value_normalization is for the critic"):
        PointNetModel(obs, {"actor": ["policy", "points"]}, "actor", 3, value_normalization=True,
                      distribution_cfg={"class_name": "rsl_rl.modules.distribution:GaussianDistribution"})


def test_preserve_outputs_keeps_the_denormalised_outputs():
    """PopArt's rescale: after it, the layer's outputs denormalised with the new statistics equal its old
    outputs denormalised with the old ones (NumPy reference), for any input; a layer without a bias
    can only absorb a change of the scale."""
    import numpy as np

    from warp_afford.models.value_norm import preserve_outputs

    torch.manual_seed(0)
    lin = torch.nn.Linear(5, 1)
    x = torch.randn(9, 5)
    w, b = lin.weight.detach().double().numpy().copy(), lin.bias.detach().double().numpy().copy()
    old, new = (torch.tensor(0.0, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64)), \
        (torch.tensor(57.3, dtype=torch.float64), torch.tensor(31.2, dtype=torch.float64))
    y_old = x.double().numpy() @ w.T + b
    preserve_outputs(lin, old, new)
    with torch.no_grad():
        y_new = lin(x).double().numpy()
    assert np.allclose(y_new * 31.2 + 57.3, y_old * 1.0 + 0.0, atol=1e-4)
    assert np.allclose(lin.weight.detach().double().numpy(), w / 31.2, rtol=1e-6)
    assert not np.allclose(y_new, y_old)  # the head's own outputs did change
    nob = torch.nn.Linear(3, 1, bias=False)
    x3 = torch.randn(4, 3)
    with torch.no_grad():
        y0 = nob(x3).clone()
        preserve_outputs(nob, (torch.tensor(2.0), torch.tensor(1.0)), (torch.tensor(2.0), torch.tensor(4.0)))
        assert torch.allclose(nob(x3) * 4.0 + 2.0, y0 + 2.0, atol=1e-5)
    with pytest.raises(ValueError, match="without a bias cannot absorb a change of the mean"):
        preserve_outputs(nob, (torch.tensor(0.0), torch.tensor(1.0)), (torch.tensor(3.0), torch.tensor(1.0)))


def test_value_norm_converts_a_raw_critic_on_resume_keeping_its_values(tmp_path, rl_checkpoint):
    """A run on raw returns resumed with ``--value-norm``: its critic gets a fresh normaliser and gives
    the raw critic's values exactly; the first statistics update rescales the head so that the values
    stay (to float32 rounding) while the statistics jump to the returns' scale; the update then sees
    the rollout's values in the rescaled head's units, and later rollouts rescale nothing. Through
    run.main: the resume says so, and the new checkpoint records value_norm and the iteration it
    began at; a resume of that keeps both."""
    import shutil

    import run

    d = tmp_path / "raw"
    d.mkdir()
    shutil.copy(rl_checkpoint, d / "latest.pt")
    ck = torch.load(d / "latest.pt", weights_only=False)
    out_bias = [k for k in ck["critic_state_dict"] if k.startswith("mlp.") and k.endswith(".bias")][-1]
    ck["critic_state_dict"][out_bias] = ck["critic_state_dict"][out_bias] + 60.0  # raw values ~60
    torch.save(ck, d / "latest.pt")
    raw = make_runner(tmp_path / "a", "--task", "close_door", "--variant", "rl")
    raw.load(str(d / "latest.pt"))
    assert not raw.alg.value_norm_converted
    conv = make_runner(tmp_path / "b", "--task", "close_door", "--variant", "rl", "--value-norm", "cumulative")
    conv.load(str(d / "latest.pt"))
    alg, vn = conv.alg, conv.alg.value_normalizer
    assert alg.value_norm_converted and vn.preserve_next and float(vn.count) == 0
    obs = conv.env.get_observations()
    with torch.inference_mode():
        v_raw = raw.alg.critic(obs.clone())
        assert torch.equal(alg.critic(obs.clone()), v_raw)  # mean 0, std 1: the raw values, exactly
    head = alg._critic_head_out()
    w0 = head.weight.detach().clone()
    obs = collect_rollout(conv, returns=False)
    with torch.inference_mode():  # the rollout's values at the observation before the returns
        v_before = alg.critic(obs.clone())
        values_real = alg.storage.values.clone()
        alg.compute_returns(obs)
        v_after = alg.critic(obs.clone())
    assert float(vn.count) == alg.storage.returns.numel() and not vn.preserve_next
    assert abs(float(vn.std) - 1.0) > 0.5 or abs(float(vn.mean)) > 5.0  # the statistics moved far
    assert torch.allclose(v_after, v_before, rtol=1e-5, atol=1e-3)  # ... and the values did not
    assert not torch.allclose(head.weight, w0)
    _, seen = recorded_update(alg)
    got = torch.cat([b[0] for b in seen[:alg.num_mini_batches]]).reshape(-1).sort().values
    want = vn.normalize(values_real).reshape(-1).sort().values  # the new statistics: the rescaled head's outputs
    assert torch.allclose(got, want, atol=1e-5)
    w1 = head.weight.detach().clone()
    stats = (vn.mean.clone(), vn.std.clone())
    collect_rollout(conv)
    assert torch.equal(head.weight, w1) and not torch.equal(vn.mean, stats[0])  # no second rescale
    alg.storage.clear()

    out = run.main(["--resume", str(d / "latest.pt"), "--device", "cpu", "--value-norm", "--max-iterations", "1",  # popart
                    "--no-progress", "--log-dir", str(tmp_path / "c")])
    assert out.alg.value_norm_converted and out.run_info["value_norm"] == "popart"
    saved = torch.load(tmp_path / "c" / "latest.pt", weights_only=False)
    assert saved["run_info"]["value_norm_from"] == ck["iter"] == 1
    assert float(saved["critic_state_dict"]["value_normalizer.count"]) > 0
    args = run.parse_args(["--resume", str(tmp_path / "c" / "latest.pt"), "--device", "cpu"])
    run.check_args(args)
    assert args.value_norm == "popart" and args.value_norm_from == 1


def test_value_norm_popart_keeps_the_values_across_every_statistics_update(tmp_path):
    """``--value-norm popart``: after every rollout's statistics update the critic's head is rescaled
    so that its (denormalised) values stay, and the update sees the rollout's values in the new
    statistics' units (the head's outputs). The modes: run.py's choices are the module's, True is the
    cumulative mode of older runs, anything else is an error naming it."""
    import run

    from warp_afford.models.value_norm import VALUE_NORM_MODES, value_norm_mode

    r = make_runner(tmp_path / "pa", "--task", "close_door", "--variant", "rl", "--value-norm", "popart")
    alg, vn = r.alg, r.alg.value_normalizer
    assert vn.popart and r.run_info["value_norm"] == "popart"
    vn.update(torch.tensor([40.0, 60.0, 80.0]))
    head = alg._critic_head_out()
    for k in range(2):
        obs = collect_rollout(r, returns=False)
        with torch.inference_mode():
            v_before, w_before, stats = alg.critic(obs.clone()), head.weight.clone(), (vn.mean.clone(), vn.std.clone())
            values_real = alg.storage.values.clone()
            alg.compute_returns(obs)
            v_after = alg.critic(obs.clone())
        assert not torch.equal(vn.mean, stats[0]) and not torch.equal(head.weight, w_before)  # moved, rescaled
        assert torch.allclose(v_after, v_before, rtol=1e-5, atol=1e-3), k
        _, seen = recorded_update(alg)
        got = torch.cat([b[0] for b in seen[:alg.num_mini_batches]]).reshape(-1).sort().values
        assert torch.allclose(got, vn.normalize(values_real).reshape(-1).sort().values, atol=1e-5), k
    action = next(a for a in run.build_parser()._actions if a.dest == "value_norm")
    assert tuple(action.choices) == VALUE_NORM_MODES and action.const == "popart"
    assert (value_norm_mode(True), value_norm_mode(False), value_norm_mode("popart")) == ("cumulative", None, "popart")
    with pytest.raises(ValueError, match="value normalisation 'pop': give one of cumulative, popart"):
        value_norm_mode("pop")


def test_probe_action_mean_saturation_counts_means_beyond_the_clip_on_valid_transitions():
    """probe_kl.action_mean_saturation against NumPy: the share of |mu| > 1 over the valid transitions
    (overall and per action dimension), the p95 of |mu| and the mean std; a broken transition's
    huge mean does not count; no valid transition gives NaN, no distribution parameters {}."""
    import types

    import numpy as np
    import probe_kl

    g = torch.Generator().manual_seed(0)
    mu = 1.5 * torch.randn(4, 3, 2, generator=g)
    std = 0.5 + torch.rand(4, 3, 2, generator=g)
    valid = torch.ones(4, 3, 1, dtype=torch.bool)
    valid[2, 1] = False
    mu[2, 1] = 1e6  # a broken env's transition: excluded
    st = types.SimpleNamespace(distribution_params=(mu, std))
    out = probe_kl.action_mean_saturation(st, valid)
    keep = valid.numpy()[..., 0]
    m, s = mu.numpy()[keep], std.numpy()[keep]
    assert out["mu_beyond_clip"] == pytest.approx(float((np.abs(m) > 1).mean()))
    assert out["mu_beyond_clip_per_dim"] == pytest.approx(list((np.abs(m) > 1).mean(0)))
    assert out["mu_abs_p95"] == pytest.approx(float(np.quantile(np.abs(m), 0.95)), rel=1e-5)
    assert out["action_std_mean"] == pytest.approx(float(s.mean()), rel=1e-6)
    exact = types.SimpleNamespace(distribution_params=(torch.tensor([[[1.0, -1.0]]]), torch.ones(1, 1, 2)))
    assert probe_kl.action_mean_saturation(exact, torch.ones(1, 1, 1, dtype=torch.bool))["mu_beyond_clip"] == 0.0  # |mu| = 1 is inside
    none = probe_kl.action_mean_saturation(st, torch.zeros(4, 3, 1, dtype=torch.bool))
    assert np.isnan(none["mu_beyond_clip"]) and len(none["mu_beyond_clip_per_dim"]) == 2
    assert probe_kl.action_mean_saturation(types.SimpleNamespace(distribution_params=None), valid) == {}


@pytest.mark.parametrize("value_norm", [False, True])
def test_probe_update_start_splits_the_gradients_by_loss_and_group(tmp_path, value_norm):
    """probe_kl.update_start: the policy loss has no gradient on the critic's head and the value loss
    none on the actor's head, both reach the shared encoder; the clip factor is the one torch's
    clip_grad_norm_ gives the actor's parameters under the summed loss; the value error and the share
    beyond the clip are those of the storage (normalised with --value-norm), which is left untouched."""
    import copy

    import probe_kl

    r = make_runner(tmp_path, "--task", "close_door", "--variant", "rl", *(["--value-norm"] if value_norm else []))
    alg = r.alg
    collect_rollout(r)
    st0 = copy.deepcopy(alg.storage)
    torch.manual_seed(3)
    out = probe_kl.update_start(alg, alg.storage)
    assert torch.equal(alg.storage.returns, st0.returns) and torch.equal(alg.storage.values, st0.values)
    assert out["grad_critic_head_policy"] == 0.0 and out["grad_actor_head_value"] == 0.0
    assert out["grad_encoder_policy"] > 0.0 and out["grad_encoder_value"] > 0.0 and out["grad_critic_head_value"] > 0.0
    st = copy.deepcopy(st0)
    alg.normalize_value_targets(st)
    err = (st.returns - st.values).double()
    assert out["value_rmse"] == pytest.approx(float(err.pow(2).mean().sqrt()), rel=1e-6)
    assert out["beyond_clip"] == pytest.approx(float((err.abs() > alg.clip_param).double().mean()))
    assert out["value_normalized"] is value_norm
    mu = st0.distribution_params[0]  # the rollout's means, all transitions valid in this tiny run
    assert out["mu_beyond_clip"] == pytest.approx(float((mu.abs() > 1).double().mean()))
    assert len(out["mu_beyond_clip_per_dim"]) == mu.shape[-1]
    assert out["bounds_loss"] >= 0.0 and out["grad_critic_head_bounds"] == 0.0  # the bounds term acts on the actor only
    if value_norm:
        assert out["return_mean"] == pytest.approx(0.0, abs=1e-4)  # one rollout: the statistics are its own
        assert out["return_std"] == pytest.approx(1.0, rel=0.1)

    enc = alg.actor.cnns["points"]
    dead = out["encoder_dead_units"]
    assert sorted(dead) == ["points.global_mlp.1", "points.global_mlp.3", "points.point_mlp.1", "points.point_mlp.3"]
    seen = {}  # NumPy reference for the first layer: ReLU(W x + b) on the input the encoder gave it
    h = enc.point_mlp[0].register_forward_hook(lambda m, i, o: seen.update(x=i[0].detach().clone()))
    torch.manual_seed(3)
    probe_kl.update_start(alg, alg.storage)
    h.remove()
    import numpy as np

    x = seen["x"].reshape(-1, seen["x"].shape[-1]).double().numpy()
    y = np.maximum(x @ enc.point_mlp[0].weight.detach().double().numpy().T + enc.point_mlp[0].bias.detach().double().numpy(), 0)
    assert dead["points.point_mlp.1"][:2] == [int((y == 0).all(0).sum()), 256]
    assert dead["points.point_mlp.1"][2] == pytest.approx(float((y == 0).mean()), abs=1e-3)
    with torch.no_grad():
        b = enc.point_mlp[2].bias.clone()
        enc.point_mlp[2].bias.fill_(-1e4)  # the second per-point layer dies
    torch.manual_seed(3)
    killed = probe_kl.update_start(alg, alg.storage)["encoder_dead_units"]
    with torch.no_grad():
        enc.point_mlp[2].bias.copy_(b)
    assert killed["points.point_mlp.3"] == [256, 256, 1.0] and dead["points.point_mlp.3"][0] < 256

    torch.manual_seed(3)  # the same first mini-batch
    batch = next(iter(st.mini_batch_generator(alg.num_mini_batches, 1)))
    vn = alg.value_normalizer
    if vn is not None:
        vn.raw = True
    alg.optimizer.zero_grad()
    alg.actor(batch.observations, stochastic_output=True)
    ratio = torch.exp(alg.actor.get_output_log_prob(batch.actions) - batch.old_actions_log_prob.squeeze(-1))
    adv = batch.advantages.squeeze(-1)
    surrogate = torch.max(-adv * ratio, -adv * ratio.clamp(0.8, 1.2)).mean()
    loss = surrogate + alg.value_loss_coef * (alg.critic(batch.observations) - batch.returns).pow(2).mean()
    if vn is not None:
        vn.raw = False
    loss.backward()
    total = float(torch.nn.utils.clip_grad_norm_(alg.actor.parameters(), float("inf")))
    assert out["actor_clip_factor"] == pytest.approx(min(1.0, alg.max_grad_norm / total), rel=1e-4)
    alg.optimizer.zero_grad()

    head = [m for m in alg.actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        head.bias[:2] += 3.0  # two means beyond the soft bound: the bounds term (coef 1) on the same first mini-batch
    torch.manual_seed(3)
    pushed = probe_kl.update_start(alg, alg.storage)
    alg.actor(batch.observations.clone(), stochastic_output=True)
    mu = alg.actor.output_mean
    ref = ((mu - 1.1).clamp_min(0).square() + (-mu - 1.1).clamp_min(0).square()).sum(-1).mean()
    g_bias = torch.autograd.grad(ref, head.bias)[0]
    with torch.no_grad():
        head.bias[:2] -= 3.0
    assert pushed["bounds_loss"] == pytest.approx(float(ref.detach()), rel=1e-5) and float(ref.detach()) > 1.0
    assert pushed["grad_actor_head_bounds"] >= float(g_bias.norm()) > 0.0  # the bias is part of the head's gradient


def test_encoder_activation_builds_the_shared_pointnet_with_it_and_resumes_with_it(tmp_path, capsys):
    """``--encoder-activation lrelu``: actor and critic share one PointNet whose every layer is a
    LeakyReLU (no unit outputs 0 for all points, unlike ReLU), it trains, run_info and the
    checkpoint's train_cfg record it, a resume keeps it, and a resume asking for another one (or a
    run from before the flag, which is ReLU) is refused by name, as are the ReLU-only fused kernels."""
    import run

    r = make_runner(tmp_path / "lr", "--task", "close_door", "--variant", "rl", "--encoder-activation", "lrelu")
    enc = r.alg.actor.cnns["points"]
    assert enc is r.alg.critic.cnns["points"]
    acts = [m for m in enc.modules() if isinstance(m, (torch.nn.ReLU, torch.nn.LeakyReLU))]
    assert len(acts) == 4 and all(type(m) is torch.nn.LeakyReLU for m in acts)
    obs = collect_rollout(r, 4)
    zeros = {}
    hooks = [m.register_forward_hook(lambda m, i, o, n=n: zeros.__setitem__(n, int((o.reshape(-1, o.shape[-1]) == 0).all(0).sum())))
             for n, m in enc.named_modules() if isinstance(m, torch.nn.LeakyReLU)]
    with torch.inference_mode():
        r.alg.actor(obs.clone())  # a new tensor: the encoder's one-shot reuse of its last output does not apply
    for h in hooks:
        h.remove()
    assert len(zeros) == 4 and not any(zeros.values())
    import probe_kl  # its dead-unit count reads "<= 0 on every point" for a LeakyReLU encoder

    dead = probe_kl.update_start(r.alg, r.alg.storage)["encoder_dead_units"]
    assert sorted(dead) == ["points.global_mlp.1", "points.global_mlp.3", "points.point_mlp.1", "points.point_mlp.3"]
    with torch.no_grad():
        b = enc.point_mlp[2].bias.clone()
        enc.point_mlp[2].bias.fill_(-1e4)  # the second per-point layer's units all go negative: 0.01 x, never 0
    killed = probe_kl.update_start(r.alg, r.alg.storage)["encoder_dead_units"]
    with torch.no_grad():
        enc.point_mlp[2].bias.copy_(b)
    assert killed["points.point_mlp.3"] == [256, 256, 1.0] and dead["points.point_mlp.3"][0] < 256
    before = [p.detach().clone() for p in enc.parameters()]
    r.alg.update()
    assert any(not torch.equal(a, b) for a, b in zip(before, enc.parameters()))  # the encoder trains
    r.save(str(tmp_path / "lr" / "model_x.pt"))
    ck = torch.load(tmp_path / "lr" / "latest.pt", weights_only=False)
    assert ck["run_info"]["encoder_activation"] == "lrelu"
    assert ck["train_cfg"]["actor"]["pointnet_cfg"]["activation"] == "lrelu" == ck["train_cfg"]["critic"]["pointnet_cfg"]["activation"]
    assert resumed_args(tmp_path / "lr" / "latest.pt").encoder_activation == "lrelu"  # kept from the run
    with pytest.raises(SystemExit, match=r"--encoder-activation elu \(the run: lrelu\)"):
        resumed_args(tmp_path / "lr" / "latest.pt", "--encoder-activation", "elu")
    del ck["run_info"]["encoder_activation"]  # a run from before the flag
    torch.save(ck, tmp_path / "old.pt")
    with pytest.raises(SystemExit, match=r"--encoder-activation lrelu \(the run: relu\)"):
        resumed_args(tmp_path / "old.pt", "--encoder-activation", "lrelu")
    for flag in ("--fused-policy", "--fused-act"):
        with pytest.raises(SystemExit, match=rf"{flag} with --encoder-activation elu: the fused PointNet kernels implement ReLU only"):
            run.runner_cfg(args_for(tmp_path, flag, "--encoder-activation", "elu"), 2, True)
    with pytest.raises(SystemExit):
        run.build_parser().parse_args(["--encoder-activation", "tanh"])
    assert "--encoder-activation: invalid choice: 'tanh'" in capsys.readouterr().err


@pytest.mark.parametrize("task,mode", [("pull_drawer", "presampled"), ("open_door", "raycast")])
def test_overlapped_cp_update_reproduces_the_sequential_run_from_a_second_thread(tmp_path, task, mode):
    """--overlap-cp-update trains the CP beside the PPO update (a second thread; a side stream on CUDA):
    policy, CP, scores and maps end bitwise where the sequential order puts them (ray-cast clouds: the
    maps carried onto each step's points from the scores the CP thread wrote)."""
    import threading

    runs = {}
    for name, extra in (("seq", ()), ("overlap", ("--overlap-cp-update",))):
        torch.manual_seed(0)
        r = make_runner(tmp_path / name, "--task", task, "--cloud-mode", mode, *extra)
        assert r.loop.cfg.overlap_update == (name == "overlap") and r.run_info["overlap_cp_update"] == (name == "overlap")
        threads = []
        train_cp = r.loop._train_cp

        def recording(*a, _train=train_cp, _threads=threads):
            _threads.append(threading.current_thread())
            return _train(*a)

        r.loop._train_cp = recording
        r.learn(2)
        assert len(threads) == 2 and r.loop.num_cp_updates == 2
        assert all((t is threading.main_thread()) == (name == "seq") for t in threads)
        runs[name] = (params(r), r.loop.scores.clone(), r.env.affordance.clone(), r.env.mpo_robot.clone(), r.last_stats)
    (p_seq, s_seq, m_seq, mpo_seq, st_seq), (p_ov, s_ov, m_ov, mpo_ov, st_ov) = runs["seq"], runs["overlap"]
    assert p_seq.keys() == p_ov.keys()
    for k in p_seq:
        torch.testing.assert_close(p_ov[k], p_seq[k], rtol=0, atol=0, msg=k)
    for a, b in ((s_ov, s_seq), (m_ov, m_seq), (mpo_ov, mpo_seq)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert st_ov == st_seq and st_ov["Affordance/cp_updated"] == 1.0


def test_overlapped_cp_update_reraises_its_error_and_pairs_begin_with_finish(tmp_path):
    r = make_runner(tmp_path, "--task", "pull_drawer", "--overlap-cp-update")
    loop = r.loop

    def broken(*a):
        raise RuntimeError("CP update failed in its thread")

    loop._train_cp = broken
    loop.begin_update(0)
    with pytest.raises(RuntimeError, match="begin_update called twice"):
        loop.begin_update(0)
    with pytest.raises(RuntimeError, match="CP update failed in its thread"):
        loop.finish_update()
    with pytest.raises(RuntimeError, match="finish_update called without begin_update"):
        loop.finish_update()


def test_overlap_cp_update_refuses_several_processes(monkeypatch):
    import run

    monkeypatch.setenv("WORLD_SIZE", "2")
    args = run.build_parser().parse_args(["--device", "cpu", "--overlap-cp-update"])
    with pytest.raises(SystemExit, match="--overlap-cp-update with WORLD_SIZE=2"):
        run.distributed_rank(args)
    args = run.build_parser().parse_args(["--device", "cpu"])
    assert run.distributed_rank(args)[2] == 2


def test_overlap_cp_update_defaults_on_for_one_cuda_process_only():
    import run

    assert run.build_parser().parse_args([]).overlap_cp_update is None  # not given: the device decides
    assert run.overlap_default(None, cpu=False, world=1) is True
    assert run.overlap_default(None, cpu=True, world=1) is False
    assert run.overlap_default(None, cpu=False, world=2) is False
    assert run.overlap_default(False, cpu=False, world=1) is False  # --no-overlap-cp-update
    assert run.overlap_default(True, cpu=True, world=1) is True  # --overlap-cp-update


def test_side_stream_job_returns_its_value_from_another_thread():
    import threading

    from warp_afford.affordance.overlap import SideStreamJob

    job = SideStreamJob(lambda: (threading.current_thread().name, torch.arange(3).sum().item()), torch.device("cpu"))
    assert job.result() == ("warp-afford-cp-update", 3)
    with pytest.raises(ValueError, match="needs a side stream"):
        SideStreamJob(lambda: None, torch.device("cuda:0"))


def test_cp_every_trains_the_cp_on_every_kth_iteration_and_resumes_with_it(tmp_path):
    r = make_runner(tmp_path / "a", "--task", "pull_drawer", "--cp-every", "2")
    assert r.loop.cfg.cp_every == 2 and r.run_info["cp_every"] == 2
    seen = []
    finish = r.loop.finish_update

    def recording():
        out = finish()
        seen.append(out["Affordance/cp_updated"])
        return out

    r.loop.finish_update = recording
    r.learn(3)
    assert seen == [1.0, 0.0, 1.0] and r.loop.num_cp_updates == 2  # iterations 0 and 2
    import run

    args = run.build_parser().parse_args(["--resume", str(tmp_path / "a" / "model_1.pt"), "--device", "cpu"])
    run.check_args(args)
    assert args.cp_every == 2  # the run's own
    with pytest.raises(SystemExit, match=r"--cp-every 3 \(the run: 2\)"):
        run.check_args(run.build_parser().parse_args(["--resume", str(tmp_path / "a" / "model_1.pt"), "--cp-every", "3"]))
    with pytest.raises(SystemExit, match="--cp-every 0: give K >= 1"):
        run.check_args(run.build_parser().parse_args(["--cp-every", "0"]))
    from warp_afford.affordance.loop import AffordanceCfg

    with pytest.raises(ValueError, match="cp_every must be at least 1"):
        AffordanceCfg(cp_every=0)


def test_set_handle_weight_reaches_the_env_task_and_run_info(tmp_path):
    r = make_runner(tmp_path, "--task", "open_door", "--variant", "rl", "--set", "handle_weight=0")
    assert r.env.task.handle_weight == 0.0 and r.run_info["set"] == ["handle_weight=0"]
    r.learn(1)  # trains on the reward without the hand-to-handle term
    assert r.completed_iterations == 1



def _update_state(runner):
    """Everything an update reads or writes: the policy's and critic's weights, the optimiser, the rates,
    the storage's tensors and the RNG (a copy, for :func:`_restore_update_state`)."""
    alg = runner.alg
    st = {k: (v.clone() if torch.is_tensor(v) or hasattr(v, "clone") else
              tuple(x.clone() for x in v) if isinstance(v, tuple) else copy.deepcopy(v))
          for k, v in vars(alg.storage).items() if k != "device"}
    return dict(actor=copy.deepcopy(alg.actor.state_dict()), critic=copy.deepcopy(alg.critic.state_dict()),
                opt=copy.deepcopy(alg.optimizer.state_dict()), lr=alg.learning_rate, storage=st,
                rng=torch.get_rng_state())


def _restore_update_state(runner, s):
    alg = runner.alg
    alg.actor.load_state_dict(s["actor"])
    alg.critic.load_state_dict(s["critic"])
    alg.optimizer.load_state_dict(copy.deepcopy(s["opt"]))
    alg.learning_rate = s["lr"]
    alg._set_group_lr(alg.learning_rate)
    for k, v in s["storage"].items():
        setattr(alg.storage, k, v.clone() if hasattr(v, "clone") else
                tuple(x.clone() for x in v) if isinstance(v, tuple) else copy.deepcopy(v))
    torch.set_rng_state(s["rng"])


class _HostReads:
    """Counts the device -> host reads (``item``, ``tolist``, ``bool``, ``float``, ``int`` of a tensor)
    made while it is entered, but those of ``optimizer``'s step counters (the non-fused Adam keeps them
    on the host, also on CUDA, and reads one per parameter per step)."""

    NAMES = ("item", "tolist", "__bool__", "__float__", "__int__")

    def __init__(self, monkeypatch, optimizer):
        self.count, self.mp, self.opt = 0, monkeypatch, optimizer

    def __enter__(self):
        steps = {id(st["step"]) for st in self.opt.state.values() if torch.is_tensor(st.get("step"))}
        for name in self.NAMES:
            orig = getattr(torch.Tensor, name)

            def counted(t, *a, _orig=orig, **k):
                self.count += id(t) not in steps
                return _orig(t, *a, **k)

            self.mp.setattr(torch.Tensor, name, counted)
        return self

    def __exit__(self, *exc):
        self.mp.undo()


@pytest.mark.parametrize("flags,desired_kl", [
    ((), None),  # the schedule as it comes (its first mini-batch's KL is 0: no change, then it adapts)
    (("--lr-min", "1e-6", "--lr-max", "4e-4", "--log-std-lr", "1e-2", "--bounds-loss-coef", "0.1",
      "--value-norm"), 1e-12),  # every KL too large: the rate falls to the scaled floor; hooks, groups, value norm
    (("--kl-schedule", "update", "--lr-max", "3e-4"), 1e12),  # one rate per update, adapted after it
    (("fused",), 1e12),  # the fused Adam (CUDA's path; here on the CPU): every KL too small, the rate climbs
])
def test_sync_free_update_reproduces_rsl_rls_update_with_a_fixed_number_of_host_reads(tmp_path, monkeypatch,
                                                                                       flags, desired_kl):
    """``--sync-free-update``: from the same weights, optimiser, rollout and RNG, the sync-free loop gives
    the same weights, optimiser state, rates and logged losses as rsl-rl's update, bit for bit on the CPU,
    over several updates; its host reads do not grow with the mini-batch count (rsl-rl's: 5 more per
    mini-batch: the schedule's KL tests and three loss reads)."""
    import run

    fused = flags == ("fused",)
    r = make_runner(tmp_path / "r", "--task", "close_door", "--variant", "rl", *(() if fused else flags))
    alg = r.alg
    if fused:
        collect_rollout(r)
        alg.update()  # Adam's step counters exist, on the host
        alg._fused_for_tensor_rate(devices=("cpu",))
        assert all(g["fused"] and not g["foreach"] for g in alg.optimizer.param_groups)
        assert all(st["step"].dtype == torch.float32 for st in alg.optimizer.state.values())
    assert alg.sync_free is False and run.runner_cfg(args_for(tmp_path, "--sync-free-update"), 2, True)[0][
        "algorithm"]["sync_free"] is True
    if desired_kl is not None:
        alg.desired_kl = desired_kl
    reads = {}
    for it in range(3):
        collect_rollout(r)
        start = _update_state(r)
        outs, states = [], []
        for sync_free in (False, True):
            _restore_update_state(r, start)
            alg.sync_free = sync_free
            with _HostReads(monkeypatch, alg.optimizer) as h:
                outs.append(alg.update())
            reads.setdefault(sync_free, []).append(h.count)
            states.append(_update_state(r))
        assert outs[0] == outs[1], it
        a, b = states
        assert a["lr"] == b["lr"]
        for part in ("actor", "critic"):
            for k in a[part]:
                assert torch.equal(a[part][k], b[part][k]), (it, part, k)
        for i, sa in a["opt"]["state"].items():
            for k, v in sa.items():
                assert torch.equal(v, b["opt"]["state"][i][k]), (it, i, k)
        assert a["opt"]["param_groups"] == b["opt"]["param_groups"]  # float rates again between updates
        assert all(isinstance(g["lr"], float) for g in alg.optimizer.param_groups)
    if desired_kl == 1e-12:
        assert alg.step_learning_rate < 3e-4  # the schedule moved, on the device
    if not flags:  # the flag reaches AffordPPO through the runner's algorithm cfg, and a run trains with it
        on = make_runner(tmp_path / "on", "--task", "close_door", "--variant", "rl", "--sync-free-update")
        assert on.alg.sync_free is True
        on.learn(1)
        assert on.completed_iterations == 1 and os.path.isfile(tmp_path / "on" / "latest.pt")
    # more mini-batches: rsl-rl reads 5 more times per mini-batch (adaptive), the sync-free loop no more
    alg.num_mini_batches *= 2
    collect_rollout(r)
    start = _update_state(r)
    more = {}
    for sync_free in (False, True):
        _restore_update_state(r, start)
        alg.sync_free = sync_free
        with _HostReads(monkeypatch, alg.optimizer) as h:
            alg.update()
        more[sync_free] = h.count
    assert more[True] == reads[True][-1] <= 8, (more, reads)  # the rate, the losses and the figures of AffordPPO.update
    added = alg.num_learning_epochs * alg.num_mini_batches // 2
    if alg.schedule == "adaptive":  # 3 loss reads, and 1-2 KL tests (rsl-rl's comparisons stop at the first false)
        assert more[False] - reads[False][-1] >= 4 * added, (more, reads)
    else:
        assert more[False] - reads[False][-1] == 3 * added, (more, reads)
