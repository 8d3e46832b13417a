"""PointNet encoder / actor-critic model with rsl-rl 5.5 (unchanged) on CPU."""

from __future__ import annotations

import math
import os

import pytest
import torch
from tensordict import TensorDict

from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from warp_afford.models import PointNetEncoder, PointNetModel, default_train_cfg, export_policy

E, A, S, P, C = 8, 3, 5, 32, 6


@pytest.fixture(autouse=True, scope="module")
def _single_thread(single_thread):
    """One intra-op thread for this module's tiny ops (conftest.single_thread)."""

# torch 2.13 marks TorchScript and the TorchScript-based ONNX path as deprecated; they still work.
_quiet_export = pytest.mark.filterwarnings(
    "ignore:.*torch.jit.*:DeprecationWarning", "ignore::DeprecationWarning:torch.onnx", "ignore::FutureWarning"
)


class FakePointEnv(VecEnv):
    """Random observations {"policy": [E, S], "points": [E, P, C]}, random rewards, 10-step episodes."""

    def __init__(self, num_envs: int = E, seed: int = 0):
        self.num_envs = num_envs
        self.num_actions = A
        self.max_episode_length = 10
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.device = "cpu"
        self.cfg = {}
        self.gen = torch.Generator().manual_seed(seed)
        self.obs = self._sample()

    def _sample(self) -> TensorDict:
        return TensorDict(
            {
                "policy": torch.randn(self.num_envs, S, generator=self.gen),
                "points": torch.randn(self.num_envs, P, C, generator=self.gen),
            },
            batch_size=[self.num_envs],
        )

    def get_observations(self) -> TensorDict:
        return self.obs

    def step(self, actions: torch.Tensor):
        assert actions.shape == (self.num_envs, A)
        self.episode_length_buf += 1
        dones = self.episode_length_buf >= self.max_episode_length
        self.episode_length_buf[dones] = 0
        self.obs = self._sample()
        rewards = torch.randn(self.num_envs, generator=self.gen)
        return self.obs, rewards, dones.long(), {"time_outs": dones.clone(), "log": {"/fake": 1.0}}


def _obs(n: int = E, seed: int = 0) -> TensorDict:
    return FakePointEnv(n, seed).get_observations()


def _groups() -> dict[str, list[str]]:
    return {"actor": ["policy", "points"], "critic": ["policy", "points"]}


def _actor(**kw) -> PointNetModel:
    cfg = default_train_cfg()["actor"]
    cfg.pop("class_name")
    cfg.update(kw)
    torch.manual_seed(0)
    return PointNetModel(_obs(), _groups(), "actor", A, **cfg)


# ----------------------------------------------------------------------------- encoder / model


def test_encoder_shapes_and_permutation_invariance():
    enc = PointNetEncoder(C)
    assert enc.output_dim == 128
    # per-point [C + 3 (mean xyz), 256, 256]; global 256 -> 256 -> 128
    lin = [m for m in enc.point_mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in lin] == [(C + 3, 256), (256, 256)]
    glin = [m for m in enc.global_mlp if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in glin] == [(256, 256), (256, 128)]
    x = torch.randn(4, 50, C)
    y = enc(x)
    assert y.shape == (4, 128)
    assert torch.allclose(enc(x[:, torch.randperm(50)]), y, atol=1e-5)
    # the pooling, written out: channels [:128] max-pooled, [128:] mean-pooled over the points
    xyz = x[..., :3]
    centred = torch.cat([xyz - xyz.mean(1, keepdim=True), x[..., 3:], xyz.mean(1, keepdim=True).expand_as(xyz)], -1)
    h = enc.point_mlp(centred)
    want = enc.global_mlp(torch.cat([h[..., :128].amax(1), h[..., 128:].mean(1)], -1))
    torch.testing.assert_close(y, want, rtol=1e-5, atol=1e-6)
    plain_max = PointNetEncoder(C, max_channels=256)  # every channel max-pooled
    torch.testing.assert_close(plain_max(x), plain_max.global_mlp(plain_max.point_mlp(centred).amax(1)),
                               rtol=1e-5, atol=1e-6)


def test_model_shapes_and_latent():
    actor = _actor()
    torch.manual_seed(1)
    critic = PointNetModel(_obs(), _groups(), "critic", 1, hidden_dims=[512, 512, 64])
    obs = _obs()
    assert actor.obs_groups == ["policy"] and actor.obs_groups_pc == ["points"]
    assert actor.get_latent(obs).shape == (E, S + 128)
    assert actor(obs).shape == (E, A)
    assert actor(obs, stochastic_output=True).shape == (E, A)
    assert critic(obs).shape == (E, 1)
    widths = [m.out_features for m in actor.mlp if isinstance(m, torch.nn.Linear)]
    assert widths == [512, 512, 64, A]
    assert all(isinstance(m, torch.nn.ELU) for m in actor.mlp if not isinstance(m, torch.nn.Linear))


def test_points_only_and_two_point_groups():
    obs = _obs()
    obs["fingers"] = torch.randn(E, 8, 4)
    groups = {"actor": ["points", "fingers"], "critic": ["points"]}
    actor = PointNetModel(obs, groups, "actor", A, obs_normalization=True)
    assert actor.get_latent(obs).shape == (E, 256)
    assert actor(obs).shape == (E, A)
    actor.update_normalization(obs)  # no 1-D groups: no-op
    with pytest.raises(ValueError):
        PointNetModel(obs, {"actor": ["policy"]}, "actor", A)  # no point cloud


def test_obs_normalization_only_1d():
    actor = _actor(obs_normalization=True)
    obs = _obs()
    obs["policy"] = obs["policy"] * 3.0 + 5.0
    actor.train()
    actor.update_normalization(obs)
    assert torch.allclose(actor.obs_normalizer.mean, obs["policy"].mean(0), atol=1e-5)
    assert actor.obs_normalizer.mean.shape == (S,)


def test_std_is_not_squared():
    actor = _actor()
    obs = _obs()
    actor(obs, stochastic_output=True)
    assert torch.allclose(actor.output_std, torch.ones(E, A))  # init noise std 1.0
    with torch.no_grad():
        actor.distribution.log_std_param.copy_(torch.log(torch.tensor([0.5, 0.2, 0.8])))
    actions = actor(obs, stochastic_output=True)
    std = actor.output_std
    assert torch.allclose(std[0], torch.tensor([0.5, 0.2, 0.8]))  # exp(param), not exp(param)^2
    assert torch.allclose(std.log(), actor.distribution.log_std_param.expand(E, A))
    mean = actor(obs)
    ref = torch.distributions.Normal(mean, torch.tensor([0.5, 0.2, 0.8])).log_prob(actions).sum(-1)
    assert torch.allclose(actor.get_output_log_prob(actions), ref, atol=1e-5)
    # scalar parameterisation: std equals the parameter itself
    scalar = _actor(distribution_cfg={"class_name": "GaussianDistribution", "init_std": 0.3, "std_type": "scalar"})
    scalar(obs, stochastic_output=True)
    assert torch.allclose(scalar.output_std, torch.full((E, A), 0.3))


def test_default_train_cfg_reference_values():
    cfg = default_train_cfg()
    alg = cfg["algorithm"]
    assert cfg["num_steps_per_env"] == 16
    assert (alg["num_learning_epochs"], alg["num_mini_batches"]) == (2, 8)
    assert (alg["clip_param"], alg["gamma"], alg["lam"], alg["value_loss_coef"]) == (0.2, 0.99, 0.95, 2.0)
    assert (alg["learning_rate"], alg["schedule"], alg["desired_kl"]) == (3e-4, "adaptive", 0.008)
    assert (alg["max_grad_norm"], alg["entropy_coef"]) == (1.0, 0.0)
    assert cfg["actor"]["distribution_cfg"]["init_std"] == 1.0
    assert cfg["actor"]["hidden_dims"] == [512, 512, 64] and cfg["actor"]["activation"] == "elu"
    assert cfg["obs_groups"] == _groups()
    assert cfg["actor"]["class_name"] == "warp_afford.models.actor_critic:PointNetModel"
    assert default_train_cfg(num_steps_per_env=4)["num_steps_per_env"] == 4


# ----------------------------------------------------------------------------- rsl-rl runner


def _runner(seed: int = 0, share: bool = True) -> OnPolicyRunner:
    torch.manual_seed(seed)
    return OnPolicyRunner(FakePointEnv(seed=seed), default_train_cfg(share_encoder=share), log_dir=None, device="cpu")


@pytest.mark.parametrize("share", [True, False])
def test_on_policy_runner_learn(share):
    runner = _runner(share=share)
    alg = runner.alg
    assert isinstance(alg.actor, PointNetModel) and isinstance(alg.critic, PointNetModel)
    assert (alg.critic.cnns is alg.actor.cnns) is share
    params = alg.optimizer.param_groups[0]["params"]
    assert len(params) == len({id(p) for p in params})  # no parameter twice in the optimiser
    enc_before = [p.detach().clone() for p in alg.actor.cnns.parameters()]
    head_before = [p.detach().clone() for p in alg.critic.mlp.parameters()]
    runner.learn(2)
    assert runner.current_learning_iteration == 1
    assert any(not torch.equal(a, b) for a, b in zip(enc_before, alg.actor.cnns.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(head_before, alg.critic.mlp.parameters()))
    assert all(torch.isfinite(p).all() for p in alg.actor.parameters())
    assert math.isfinite(alg.learning_rate)


def test_critical_max_backward_trains_the_same_policy():
    """Two PPO iterations (rsl-rl's update, shared encoder, float32) with the max-pooled half's
    gradient through its argmax points only end at the dense run's weights, to float32 rounding."""
    runs = []
    for mode in ("dense", "critical"):
        cfg = default_train_cfg(share_encoder=True)
        for part in ("actor", "critic"):
            cfg[part]["pointnet_cfg"] = {**cfg[part].get("pointnet_cfg", {}), "max_backward": mode}
        torch.manual_seed(0)
        runner = OnPolicyRunner(FakePointEnv(seed=0), cfg, log_dir=None, device="cpu")
        assert runner.alg.actor.cnns["points"].max_backward == mode
        init = [p.detach().clone() for p in runner.alg.actor.parameters()]
        runner.learn(2)
        runs.append([p.detach().clone() for p in runner.alg.actor.parameters()])
    step = max(float((a - b).abs().max()) for a, b in zip(runs[0], init))  # what training moved
    apart = max(float((a - b).abs().max()) for a, b in zip(runs[0], runs[1]))
    assert apart < 1e-3 * step, (apart, step)


def test_runner_save_load_identical_actions(tmp_path):
    runner = _runner(0)
    runner.learn(1)
    path = str(tmp_path / "model.pt")
    runner.save(path)
    obs = _obs(seed=7)
    with torch.no_grad():
        a1 = runner.get_inference_policy()(obs)
        v1 = runner.alg.critic(obs)

    other = _runner(1)
    with torch.no_grad():
        assert not torch.allclose(other.get_inference_policy()(obs), a1)
    other.load(path)
    with torch.no_grad():
        assert torch.equal(other.get_inference_policy()(obs), a1)
        assert torch.equal(other.alg.critic(obs), v1)  # shared encoder restored via the actor
    assert other.current_learning_iteration == runner.current_learning_iteration


@_quiet_export
def test_export_torchscript_matches(tmp_path):
    runner = _runner(0)
    runner.learn(1)
    policy = runner.get_inference_policy()
    obs = _obs(seed=3)
    path = export_policy(policy, str(tmp_path / "policy.pt"), obs)
    loaded = torch.jit.load(path)
    obs_1d, points = policy.export_inputs(obs)
    with torch.no_grad():
        expected = policy(obs)
        assert torch.allclose(loaded(obs_1d, points), expected, atol=1e-6)
    # rsl-rl's own exporter works with the model as well
    runner.export_policy_to_jit(str(tmp_path), "rsl_policy.pt")
    with torch.no_grad():
        assert torch.allclose(torch.jit.load(str(tmp_path / "rsl_policy.pt"))(obs_1d, points), expected, atol=1e-6)


@_quiet_export
def test_export_torchscript_with_normalizer_and_points_only(tmp_path):
    obs = _obs(seed=5)
    actor = _actor(obs_normalization=True)
    shifted = obs.clone()
    shifted["policy"] = shifted["policy"] * 2.0 + 1.0
    actor.update_normalization(shifted)
    actor.eval()
    loaded = torch.jit.load(export_policy(actor, str(tmp_path / "norm.pt"), obs))
    with torch.no_grad():
        assert torch.allclose(loaded(*actor.export_inputs(obs)), actor(obs), atol=1e-6)
    points_only = PointNetModel(obs, {"actor": ["points"]}, "actor", A).eval()
    loaded = torch.jit.load(export_policy(points_only, str(tmp_path / "pts.pt"), obs))
    obs_1d, points = points_only.export_inputs(obs)
    assert obs_1d.shape == (E, 0)
    with torch.no_grad():
        assert torch.allclose(loaded(obs_1d, points), points_only(obs), atol=1e-6)


@_quiet_export
def test_export_onnx_matches(tmp_path):
    pytest.importorskip("onnx")
    from onnx.reference import ReferenceEvaluator

    policy = _actor().eval()
    obs = _obs(seed=4)
    path = export_policy(policy, str(tmp_path / "policy.onnx"), obs[:1], format="onnx")  # traced at batch 1
    assert sorted(os.listdir(tmp_path)) == ["policy.onnx"]  # self-contained: no .data file beside it
    obs_1d, points = policy.export_inputs(obs)  # run at the full batch: the batch axis is dynamic
    assert obs_1d.shape[0] > 1
    out = ReferenceEvaluator(path).run(None, {"obs": obs_1d.numpy(), "points": points[0].numpy()})[0]
    with torch.no_grad():
        assert torch.allclose(torch.from_numpy(out), policy(obs), atol=1e-5)


@_quiet_export
def test_export_onnx_falls_back_to_the_torchscript_exporter(tmp_path, monkeypatch):
    """A torch whose torch.onnx.export lacks the dynamo arguments gets the TorchScript-based exporter,
    batch axis dynamic all the same (checked at two batch sizes inside export_policy)."""
    pytest.importorskip("onnx")
    real = torch.onnx.export

    def old_export(*args, **kwargs):
        if "dynamo" in kwargs or "dynamic_shapes" in kwargs:
            raise TypeError("export() got an unexpected keyword argument 'dynamo'")
        return real(*args, dynamo=False, **kwargs)

    monkeypatch.setattr(torch.onnx, "export", old_export)
    policy = _actor().eval()
    path = export_policy(policy, str(tmp_path / "old.onnx"), _obs(seed=5)[:1], format="onnx")
    assert os.path.isfile(path)


def test_shared_encoder_encodes_once_for_actor_then_critic_and_never_reuses_stale_output():
    from warp_afford.models.pointnet import PointNetEncoder as Enc

    enc = Enc(C)
    enc.reuse_last = True
    calls = []
    orig = enc._encode
    enc._encode = lambda p: (calls.append(1), orig(p))[1]
    x = torch.randn(3, 20, C)
    y1 = enc(x)
    y2 = enc(x)  # the critic's call on the very same tensor: reused
    assert len(calls) == 1 and y2 is y1
    enc(x)  # one-shot: a third call recomputes
    assert len(calls) == 2
    enc(x.clone())  # another tensor object with the same values: recomputed
    enc(x)
    assert len(calls) == 4
    with torch.no_grad():
        enc.point_mlp[0].weight.add_(1.0)  # an optimiser step bumps the weights' version
    y3 = enc(x)
    assert len(calls) == 5 and not torch.allclose(y3, y1)
    with torch.no_grad():  # a different grad mode never reuses
        enc(x)
    assert len(calls) == 6
    # Gradients through the reused output equal those of two separate encodings.
    ref = Enc(C)
    ref.load_state_dict(enc.state_dict())
    enc._last = None
    x = torch.randn(3, 20, C)
    (enc(x).sum() + 2.0 * enc(x).square().sum()).backward()
    (ref(x).sum() + 2.0 * ref(x).square().sum()).backward()
    for a, b in zip(enc.parameters(), ref.parameters()):
        torch.testing.assert_close(a.grad, b.grad)


def test_shared_encoder_model_pair_matches_unshared_outputs():
    actor = _actor()
    assert not actor.cnns["points"].reuse_last
    torch.manual_seed(1)
    critic = PointNetModel(_obs(), _groups(), "critic", 1, hidden_dims=[512, 512, 64], cnns=actor.cnns)
    assert actor.cnns["points"].reuse_last  # set by the model that shares it
    obs = _obs()
    a1, v1 = actor(obs), critic(obs)
    enc = actor.cnns["points"]
    enc.reuse_last = False
    a2, v2 = actor(obs), critic(obs)
    torch.testing.assert_close(a1, a2)
    torch.testing.assert_close(v1, v2)


def test_encoder_precision_option():
    with pytest.raises(ValueError, match="precision"):
        PointNetEncoder(C, precision="fp16")
    enc = PointNetEncoder(C, precision="bf16")  # CPU inputs: float32 path
    x = torch.randn(2, 10, C)
    assert enc(x).dtype == torch.float32
    import copy

    enc.reuse_last = True
    enc(x.requires_grad_())
    copy.deepcopy(enc)  # the kept output (a non-leaf tensor) never travels with copies


def test_compiled_encoder_matches_eager():
    # float64: a float32 rounding difference could flip a max-pool argmax or a ReLU at ~0 and move a
    # whole gradient entry; in float64 the two paths agree to ~1e-12.
    torch.manual_seed(0)
    enc = PointNetEncoder(C).double()
    comp = PointNetEncoder(C, compile=True).double()
    comp.load_state_dict(enc.state_dict())
    x = torch.randn(3, 40, C, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(comp(x), enc(x), rtol=1e-9, atol=1e-9)
    comp(x).sum().backward()
    enc(x).sum().backward()
    for a, b in zip(comp.parameters(), enc.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-8, atol=1e-9)
    assert comp.compile and comp._compiled is not None  # really compiled, not the eager fallback


def _grads(enc, x, w):
    y = enc(x)
    return y, torch.autograd.grad((y * w).sum(), list(enc.parameters()))


@pytest.mark.parametrize("activation", ["relu", "elu"])
def test_critical_max_backward_matches_dense(activation):
    """``max_backward='critical'`` gives the dense path's output and weight gradients (float64: equal
    to rounding), for clouds of random points, one point, repeated points (a padded cloud: the copies
    tie exactly), an all-dead ReLU channel, every channel max-pooled, and compiled; where no gradient
    is recorded it is the dense path itself."""
    torch.manual_seed(0)
    kw = dict(activation=activation)
    dense = PointNetEncoder(C, **kw).double()
    crit = PointNetEncoder(C, max_backward="critical", **kw).double()
    crit.load_state_dict(dense.state_dict())
    g = torch.Generator().manual_seed(3)
    w = torch.randn(128, dtype=torch.float64, generator=g)
    x = torch.randn(4, 37, C, dtype=torch.float64, generator=g)
    x[1, 20:] = x[1, :17]  # repeated points
    x[2, 1:] = x[2, :1]  # one point, repeated 37 times
    if activation == "relu":  # channel 5 dead everywhere: its max is 0 and its gradient 0 in both
        with torch.no_grad():
            crit.point_mlp[2].bias[5] = dense.point_mlp[2].bias[5] = -1e3
    for xs in (x, x[:, :1]):
        (y0, g0), (y1, g1) = _grads(dense, xs, w), _grads(crit, xs, w)
        torch.testing.assert_close(y1, y0, rtol=1e-12, atol=1e-12)
        for a, b in zip(g1, g0):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    if activation == "relu":
        assert g0[2][5].abs().max() == 0 == g1[2][5].abs().max()  # the dead channel's weight row
    with torch.no_grad():  # no gradient recorded: the plain path, bit for bit
        assert torch.equal(crit(x), dense(x))
    every = PointNetEncoder(C, max_channels=256).double()
    every_c = PointNetEncoder(C, max_channels=256, max_backward="critical").double()
    every_c.load_state_dict(every.state_dict())
    (y0, g0), (y1, g1) = _grads(every, x, w), _grads(every_c, x, w)
    torch.testing.assert_close(y1, y0, rtol=1e-12, atol=1e-12)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    comp = PointNetEncoder(C, max_backward="critical", compile=True, **kw).double()
    comp.load_state_dict(dense.state_dict())
    (y1, g1), (y0, g0) = _grads(comp, x, w), _grads(dense, x, w)
    assert comp._compiled is not None
    torch.testing.assert_close(y1, y0, rtol=1e-9, atol=1e-9)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9)


def test_critical_max_backward_sends_each_channel_to_its_argmax_point():
    """Every channel max-pooled: the gradient reaching the last per-point layer's input is non-zero
    exactly at each live channel's argmax point, as dense autograd's; and autograd keeps no
    per-point output of that layer for the backward (the dense path keeps ``[B, P, 256]``), so the
    two backward GEMMs over all points are really gone; with an earlier layer in front, the backward
    scatters nothing back over the points. Bad modes are refused."""
    with pytest.raises(ValueError, match="max_backward must be one of"):
        PointNetEncoder(C, max_backward="sparse")
    from warp_afford.models.pointnet import pooled_critical

    torch.manual_seed(0)
    last = torch.nn.Linear(16, 256).double()  # the last per-point layer, fed [B, P, 16] inputs directly
    enc = PointNetEncoder(C, max_channels=256, subtract_mean_coords=False, max_backward="critical")
    enc.point_mlp = torch.nn.Sequential(last, torch.nn.ReLU())
    h = torch.randn(2, 50, 16, dtype=torch.float64, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(tuple(t.shape)) or t, lambda t: t):
        last(h).relu().amax(dim=1)  # the dense path, for contrast
    assert (2, 50, 256) in saved  # dense: the layer's per-point output is kept
    saved.clear()
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(tuple(t.shape)) or t, lambda t: t):
        pooled = pooled_critical(enc, h)
    assert not [sh for sh in saved if len(sh) == 3 and sh[:2] == (2, 50) and sh[2] not in (0, 16)], saved
    pooled.sum().backward()
    out = last(h).relu()
    got = h.grad.abs().sum(-1) > 0  # [2, 50]: the points that got a gradient
    want = torch.zeros_like(got)
    for b in range(2):
        live = out[b].amax(dim=0) > 0  # channels whose max passes the ReLU
        want[b, out[b].argmax(dim=0)[live]] = True
    assert torch.equal(got, want) and got.sum() < got.numel()
    dense_grad = torch.autograd.grad(out.amax(dim=1).sum(), h)[0]
    torch.testing.assert_close(h.grad, dense_grad, rtol=1e-12, atol=1e-12)

    # the reference layout (two per-point layers): the critical rows are recomputed from the input, so
    # the backward scatters nothing into a [B, P, D] gradient (the argmax rows' gradient stays [B, k, .])
    from torch.utils._python_dispatch import TorchDispatchMode

    class Ops(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            ops.append(str(func))
            return func(*args, **(kwargs or {}))

    enc2 = PointNetEncoder(C, max_backward="critical").double()
    x = torch.randn(3, 40, C, dtype=torch.float64)
    y = pooled_critical(enc2, x)
    ops = []
    with Ops():
        y.sum().backward()
    assert ops and not [o for o in ops if "scatter" in o or "index_put" in o or "index_add" in o], ops


def test_compiled_encoder_pads_new_batch_sizes_to_one_bucket(monkeypatch):
    """Mini-batches that lost a few broken rows reuse a compiled size (no recompile per size); the
    zero padding changes no output and no gradient."""
    from warp_afford.models.pointnet import compile_bucket

    assert [compile_bucket(b) for b in (0, 1, 64, 65, 129, 4092, 8184, 8192, 8193, 8200)] == [
        0, 1, 64, 65, 130, 4096, 8192, 8192, 8320, 8320]
    seen = []

    def recording_compile(fn, **kw):
        assert kw.get("dynamic") is False
        return lambda x: (seen.append(x.shape[0]), fn(x))[1]

    monkeypatch.setattr(torch, "compile", recording_compile)
    torch.manual_seed(0)
    enc = PointNetEncoder(C).double()
    comp = PointNetEncoder(C, compile=True).double()
    comp.load_state_dict(enc.state_dict())
    g = torch.Generator().manual_seed(2)
    # 40 new; 37 new (40 > 37 + 37 // 16); 39 and 40 reuse 40; 36 reuses 37 (36 + 2 >= 37)
    for B in (40, 37, 39, 40, 36):
        x = torch.randn(B, 24, C, dtype=torch.float64, generator=g)
        comp.zero_grad()
        enc.zero_grad()
        y = comp(x)
        assert y.shape == (B, enc.output_dim)
        torch.testing.assert_close(y, enc(x), rtol=1e-10, atol=1e-10)
        (y ** 2).sum().backward()
        (enc(x) ** 2).sum().backward()
        for a, b in zip(comp.parameters(), enc.parameters()):  # padded rows add no gradient
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-9, atol=1e-10)
    assert seen == [40, 37, 40, 40, 37] and comp._compiled_sizes == {37, 40}
    # a full mini-batch above the graphs compiled so far opens one bucket; its smaller neighbours reuse it
    comp._compiled_sizes = {8320}
    assert [comp.compiled_size(b) for b in (8200, 8150, 8193, 7800, 8300)] == [8320, 8320, 8320, 7808, 8320]


def test_compiled_encoder_really_reuses_one_graph_per_size():
    """Counted by Dynamo itself (backend 'eager': the graph capture and its guards, no C++ build):
    sizes that reuse a compiled size add no graph; each new size and grad mode adds one."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    comp = PointNetEncoder(C, compile=True)
    comp.compile_backend = "eager"
    g = torch.Generator().manual_seed(3)

    def graphs():
        return counters["stats"]["unique_graphs"]

    before = graphs()
    for B in (40, 39, 38, 40):  # one size: 40
        comp(torch.randn(B, 24, C, generator=g)).sum().backward()
    assert graphs() - before == 1 and comp._compiled_sizes == {40}
    comp(torch.randn(30, 24, C, generator=g)).sum().backward()  # 30 + 1 < 40: a new size
    assert graphs() - before == 2
    with torch.no_grad():  # acting: another grad mode, then reused
        comp(torch.randn(40, 24, C, generator=g))
        comp(torch.randn(39, 24, C, generator=g))
    assert graphs() - before == 3 and comp._compiled_sizes == {30, 40}


def test_compile_failure_warns_and_runs_eagerly(monkeypatch):
    def broken_compile(fn, **kw):
        def run(*a):
            raise RuntimeError("no C compiler found")
        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    torch.manual_seed(0)
    enc = PointNetEncoder(C)
    comp = PointNetEncoder(C, compile=True)
    comp.load_state_dict(enc.state_dict())
    x = torch.randn(2, 16, C)
    with pytest.warns(UserWarning, match="no C compiler found"):
        y = comp(x)
    torch.testing.assert_close(y, enc(x))
    assert not comp.compile  # later calls go straight to the eager path
    torch.testing.assert_close(comp(x), enc(x))
