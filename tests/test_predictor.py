"""Contact Predictor (PointNet++ SSG) and its trainer, on CPU."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from warp_afford.affordance import (
    ContactPredictor,
    ContactPredictorConfig,
    ContactPredictorTrainer,
    affordance_concentration,
    mpo_handle_distance,
    ball_query_torch,
    farthest_point_sample_torch,
    weighted_dgt_loss,
)


@pytest.fixture(autouse=True, scope="module")
def _single_thread(single_thread):
    """One intra-op thread for this module's tiny ops (conftest.single_thread)."""


def _door_cloud(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """A 0.6 x 0.8 m plate with a handle bump at a random place; returns (points [n,3], handle centre [3])."""
    n_h = n // 8
    plate = torch.rand(n - n_h, 3, generator=g) * torch.tensor([0.6, 0.8, 0.02]) - torch.tensor([0.3, 0.4, 0.0])
    c = torch.tensor([0.0, 0.0, 0.05]) + (torch.rand(3, generator=g) - 0.5) * torch.tensor([0.4, 0.6, 0.0])
    handle = c + (torch.rand(n_h, 3, generator=g) - 0.5) * torch.tensor([0.04, 0.15, 0.06])
    pts = torch.cat([plate, handle])
    return pts[torch.randperm(n, generator=g)], c


def _dataset(k: int = 4, n: int = 512, seed: int = 1, sigma: float = 0.1):
    g = torch.Generator().manual_seed(seed)
    clouds = [_door_cloud(n, g) for _ in range(k)]
    pts = torch.stack([p for p, _ in clouds])
    centres = torch.stack([c for _, c in clouds])
    dgt = torch.exp(-((pts - centres[:, None]) ** 2).sum(-1) / sigma**2)
    return pts, dgt, centres


def _small(seed: int = 0) -> ContactPredictor:
    torch.manual_seed(seed)
    return ContactPredictor.small(use_warp_kernels=False)


# ----------------------------------------------------------------------------- geometry ops


def test_fps_known_answer_and_spread():
    line = torch.zeros(1, 10, 3)
    line[0, :, 0] = torch.arange(10.0)
    assert farthest_point_sample_torch(line, 3).tolist() == [[0, 9, 4]]  # ties -> lowest index

    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 400, 3, generator=g)
    idx = farthest_point_sample_torch(pts, 32)
    assert idx.shape == (2, 32) and idx.dtype == torch.long
    assert (idx[:, 0] == 0).all()
    for b in range(2):
        assert idx[b].unique().numel() == 32
        sel = pts[b, idx[b]]
        rnd = pts[b, :32]
        min_sel = torch.pdist(sel).min()
        min_rnd = torch.pdist(rnd).min()
        assert min_sel > 3 * min_rnd  # FPS spreads the samples out
    # S == N: every point once
    assert farthest_point_sample_torch(pts, 400)[0].sort().values.equal(torch.arange(400))


def test_ball_query_semantics():
    line = torch.zeros(1, 10, 3)
    line[0, :, 0] = torch.arange(10.0)
    idx = ball_query_torch(2.5, 4, line, line[:, [0, 5]])
    # centre 0: points 0,1,2 in the ball, padded with the first; centre 5: first 4 of 3..7
    assert idx.tolist() == [[[0, 1, 2, 0], [3, 4, 5, 6]]]

    g = torch.Generator().manual_seed(0)
    pts = torch.rand(2, 300, 3, generator=g)
    centres = pts[:, :20]
    idx = ball_query_torch(0.2, 16, pts, centres)
    assert idx.shape == (2, 20, 16)
    grouped = torch.gather(pts, 1, idx.reshape(2, -1, 1).expand(-1, -1, 3)).reshape(2, 20, 16, 3)
    assert ((grouped - centres[:, :, None]).norm(dim=-1) <= 0.2 + 1e-6).all()


# ----------------------------------------------------------------------------- network


@pytest.mark.parametrize("n", [256, 1024])
def test_reference_config_shapes_scale_down(n):
    torch.manual_seed(0)
    cfg = ContactPredictorConfig()
    assert cfg.npoints == (1024, 256, 64, 16) and cfg.radii == (0.1, 0.2, 0.4, 0.8) and cfg.nsamples == (32,) * 4
    assert cfg.feature_dim == 128
    model = ContactPredictor(config=cfg, use_warp_kernels=False).eval()
    pts = torch.rand(2, n, 3)
    with torch.no_grad():
        feat = model.point_features(pts)
        scores = model(pts)
    assert feat.shape == (2, n, 128)
    assert scores.shape == (2, n)
    assert ((scores > 0) & (scores < 1)).all()
    assert isinstance(model.head[0], torch.nn.Linear) and model.head[0].out_features == 128
    assert isinstance(model.head[1], torch.nn.LeakyReLU) and model.head[2].out_features == 1


def test_extra_features_and_tiny_clouds():
    torch.manual_seed(0)
    model = ContactPredictor.small(in_features=2, use_warp_kernels=False).eval()
    with torch.no_grad():
        assert model(torch.rand(3, 300, 3), torch.rand(3, 300, 2)).shape == (3, 300)
        assert model(torch.rand(1, 5, 3), torch.rand(1, 5, 2)).shape == (1, 5)  # fewer points than npoint
        x, f = torch.rand(2, 64, 3), torch.rand(2, 64, 2)
        assert torch.equal(model(torch.cat([x, f], -1)), model(x, f))  # packed [B, N, 3 + C] input
    with pytest.raises(ValueError):
        model(torch.rand(1, 50, 3))  # features required


def test_pluggable_fps_and_ball_query():
    calls = {"fps": 0, "bq": 0}

    def fps(xyz, s):
        calls["fps"] += 1
        return farthest_point_sample_torch(xyz, s).to(torch.int32)  # the Warp kernel returns int32

    def bq(r, k, xyz, c):
        calls["bq"] += 1
        return ball_query_torch(r, k, xyz, c)

    torch.manual_seed(0)
    model = ContactPredictor(config=ContactPredictorConfig.small(), fps_fn=fps, ball_query_fn=bq).eval()
    ref = copy.deepcopy(model)
    ref.fps_fn, ref.ball_query_fn = farthest_point_sample_torch, ball_query_torch
    pts = torch.rand(2, 256, 3)
    with torch.no_grad():
        assert torch.equal(model(pts), ref(pts))
    assert calls == {"fps": 4, "bq": 4}


def test_warp_fps_kernel_matches_torch_or_falls_back():
    torch.manual_seed(0)
    a = ContactPredictor.small(use_warp_kernels=True).eval()
    b = copy.deepcopy(a)
    b.fps_fn = farthest_point_sample_torch
    pts = torch.rand(2, 256, 3)
    with torch.no_grad():
        assert torch.equal(a(pts), b(pts))  # same samples whichever backend ran
    try:
        from warp_afford.kernels import farthest_point_sample
    except Exception:  # kernel package not available: the torch fallback was used
        assert a.fps_fn.backend == "torch"
        return
    assert a.fps_fn.backend == "warp"
    assert torch.equal(farthest_point_sample(pts, 40).long(), farthest_point_sample_torch(pts, 40))


# ----------------------------------------------------------------------------- trainer


def test_fits_synthetic_dgt():
    pts, dgt, _ = _dataset(k=4, n=512)
    trainer = ContactPredictorTrainer(_small(), lr=3e-3, rounds=1, objects_per_batch=4, seed=0)
    sr = torch.full((4,), 0.5)
    losses = [trainer.update(pts, dgt, sr)["loss"] for _ in range(60)]
    assert losses[-1] < 0.2 * losses[0]
    pred = trainer.predict(pts)
    assert pred.shape == dgt.shape
    corr = torch.corrcoef(torch.stack([pred.flatten(), dgt.flatten()]))[0, 1]
    assert corr > 0.8, float(corr)
    assert trainer.num_updates == 60 and trainer.num_steps == 60


def test_rounds_and_minibatches():
    pts, dgt, _ = _dataset(k=5, n=128)
    trainer = ContactPredictorTrainer(_small(), lr=1e-3, rounds=3, objects_per_batch=2)
    out = trainer.update(pts, dgt, torch.tensor([0.5, 0.5, 0.0, 0.5, 0.5]))
    assert out["updated"] and out["objects"] == 4
    assert out["steps"] == 3 * 2  # 4 objects with success > 0, minibatches of 2


def test_zero_success_object_contributes_no_gradient():
    # Loss level: gradient w.r.t. the zero-weight object's outputs is exactly zero.
    logits = torch.randn(3, 50, requires_grad=True)
    dgt = torch.rand(3, 50)
    weighted_dgt_loss(logits, dgt, torch.tensor([1.0, 0.0, 2.0])).backward()
    assert torch.count_nonzero(logits.grad[1]) == 0 and torch.count_nonzero(logits.grad[0]) > 0

    # Trainer level: adding an object with success 0 (and arbitrary DGT) changes nothing.
    pts, dgt, _ = _dataset(k=3, n=256)
    sr = torch.tensor([0.6, 0.0, 0.3])
    a = ContactPredictorTrainer(_small(), lr=1e-3, rounds=2, objects_per_batch=2, seed=3)
    b = ContactPredictorTrainer(_small(), lr=1e-3, rounds=2, objects_per_batch=2, seed=3)
    dgt_b = dgt.clone()
    dgt_b[1] = torch.rand_like(dgt_b[1])
    ra = a.update(pts[[0, 2]], dgt[[0, 2]], sr[[0, 2]])
    rb = b.update(pts, dgt_b, sr)
    assert ra["loss"] == rb["loss"]
    for pa, pb in zip(a.predictor.parameters(), b.predictor.parameters()):
        assert torch.equal(pa, pb)
    # (batch-norm buffers are recalibrated on all clouds afterwards: no gradient involved)


def test_success_weighting_changes_the_update():
    pts, dgt, _ = _dataset(k=2, n=256)
    a = ContactPredictorTrainer(_small(), lr=1e-3, rounds=1, objects_per_batch=2, seed=0)
    b = ContactPredictorTrainer(_small(), lr=1e-3, rounds=1, objects_per_batch=2, seed=0)
    a.update(pts, dgt, torch.tensor([0.5, 0.5]))
    b.update(pts, dgt, torch.tensor([0.9, 0.1]))
    diff = [not torch.equal(x, y) for x, y in zip(a.predictor.parameters(), b.predictor.parameters())]
    assert any(diff)


@pytest.mark.parametrize("mean_success, expect_update", [(0.0, False), (0.05, False), (0.1, False), (0.2, True)])
def test_success_gate(mean_success, expect_update):
    pts, dgt, _ = _dataset(k=2, n=128)
    trainer = ContactPredictorTrainer(_small(), lr=1e-3, rounds=1, objects_per_batch=2)
    before = copy.deepcopy(trainer.predictor.state_dict())
    out = trainer.update(pts, dgt, torch.tensor([2 * mean_success, 0.0]))
    assert out["updated"] is expect_update
    same = all(torch.equal(before[k], v) for k, v in trainer.predictor.state_dict().items())
    assert same is (not expect_update)
    if not expect_update:
        assert out["steps"] == 0 and out["loss"] != out["loss"]  # nan


def test_scale_augmentation():
    pts, _, _ = _dataset(k=6, n=256)
    trainer = ContactPredictorTrainer(_small(), scale_aug=(0.85, 1.15), seed=0)
    original = pts.clone()
    aug = trainer.augment(pts)
    assert aug.shape == pts.shape and torch.equal(pts, original)  # not in place
    c0, c1 = pts.mean(1), aug.mean(1)
    assert torch.allclose(c0, c1, atol=1e-6)  # about the centroid
    ratio = (aug - c1[:, None]).abs().amax(1) / (pts - c0[:, None]).abs().amax(1)  # per object, per axis
    assert ((ratio >= 0.85 - 1e-5) & (ratio <= 1.15 + 1e-5)).all()
    assert ratio.std() > 0.01  # per-axis, per-object random
    assert torch.equal(ContactPredictorTrainer(_small(), scale_aug=None).augment(pts), pts)


def test_checkpoint_round_trip(tmp_path):
    pts, dgt, _ = _dataset(k=3, n=256)
    sr = torch.tensor([0.5, 0.2, 0.4])
    a = ContactPredictorTrainer(_small(0), lr=1e-3, rounds=1, objects_per_batch=2, seed=5)
    for _ in range(3):
        a.update(pts, dgt, sr)
    path = tmp_path / "cp.pt"
    torch.save(a.state_dict(), path)

    b = ContactPredictorTrainer(_small(1), lr=1e-3, rounds=1, objects_per_batch=2, seed=99)
    assert not torch.equal(a.predict(pts), b.predict(pts))
    b.load_state_dict(torch.load(path, weights_only=False))
    assert torch.equal(a.predict(pts), b.predict(pts))
    assert b.num_updates == 3
    # optimiser state and RNG restored: the next update is identical too
    ra, rb = a.update(pts, dgt, sr), b.update(pts, dgt, sr)
    assert ra["loss"] == rb["loss"]
    assert torch.equal(a.predict(pts), b.predict(pts))


def test_batchnorm_recalibration_only_touches_buffers():
    pts, dgt, _ = _dataset(k=3, n=256)
    trainer = ContactPredictorTrainer(
        _small(), lr=3e-3, rounds=4, objects_per_batch=3, scale_aug=None, recalibrate_bn=False
    )
    trainer.update(pts, dgt, torch.full((3,), 0.5))
    model = trainer.predictor
    bn = model.sa[0].mlp[1]
    assert isinstance(bn, torch.nn.BatchNorm2d)

    def batch_stat_output():  # train mode = batch statistics; keep the running buffers untouched
        saved = {k: v.clone() for k, v in model.state_dict().items()}
        model.train()
        with torch.no_grad():
            out = model(pts)
        model.load_state_dict(saved)
        return out

    target = batch_stat_output()
    err_lagging = (trainer.predict(pts) - target).abs().mean()
    params = [p.detach().clone() for p in model.parameters()]
    lagging = bn.running_mean.clone()
    trainer.recalibrate_batchnorm(pts)
    assert all(torch.equal(a, b) for a, b in zip(params, model.parameters()))
    assert not torch.equal(lagging, bn.running_mean) and bn.momentum == 0.1
    # (the residual comes from the unbiased running variance vs the biased batch variance)
    err_recal = (trainer.predict(pts) - target).abs().mean()
    assert err_recal < 0.01 and err_recal < 0.1 * err_lagging, (float(err_recal), float(err_lagging))


def test_predict_is_eval_and_chunked():
    pts, _, _ = _dataset(k=5, n=128)
    model = _small()
    trainer = ContactPredictorTrainer(model, predict_batch_size=2)
    model.train()
    out = trainer.predict(pts)
    assert model.training  # mode restored
    model.eval()
    with torch.no_grad():
        full = model(pts)
    assert out.shape == (5, 128) and not out.requires_grad
    assert torch.allclose(out, full, atol=1e-6)


def test_affordance_concentration():
    points = torch.tensor([[[0.0, 0, 0], [0.03, 0, 0], [0.2, 0, 0], [0.0, 0.5, 0]]]).repeat(2, 1, 1)
    scores = torch.tensor([[0.5, 0.3, 0.2, 0.0], [0.0, 0.0, 0.0, 0.0]])
    centre = torch.zeros(2, 3)
    conc = affordance_concentration(points, scores, centre, radius=0.05)
    assert conc.shape == (2,)
    assert conc[0].item() == pytest.approx(0.8)
    assert conc[1].item() == 0.0
    # a handle box: points within 5 cm of the box count, along a long bar too
    bar = torch.tensor([[[0.15, 0, 0], [0.18, 0.0, 0.04], [0.0, 0.0, 0.07], [0.26, 0, 0]]])
    s = torch.ones(1, 4)
    half = torch.tensor([[0.15, 0.01, 0.01]])
    conc = affordance_concentration(bar, s, torch.zeros(1, 3), half, radius=0.05)
    assert conc.item() == pytest.approx(2 / 4)  # in the box; gap (0.03, 0, 0.03) = 4.2 cm; not 6 and 11 cm
    assert affordance_concentration(bar, s, torch.zeros(1, 3), radius=0.05).item() == 0.0  # centre only


def test_loop_concentration_is_one_for_a_map_on_the_handle():
    """A map that scores exactly the canonical points inside each object's handle box has
    concentration 1, also on long bars (the centre-distance measure gave 0.17 on drawer 0)."""
    from conftest import small_env

    from warp_afford.affordance.loop import AffordanceCfg, AffordanceLoop

    env = small_env("pull_drawer", [0, 1], cloud__num_points=1024, cloud__num_surface=4096)
    loop = AffordanceLoop(env, AffordanceCfg(variant="ours", cp_small=True))
    inside = ((loop.points_part0 - loop.handle_center_p[:, None]).abs() <= loop.handle_half_extents_p[:, None]).all(-1)
    assert bool(inside.any(1).all())  # every object has cloud points on its handle
    assert float(loop.handle_half_extents_p[0].max()) > 0.1  # a long bar
    loop.scores.copy_(inside.float())
    torch.testing.assert_close(loop.concentration(), torch.ones(2))
    torch.testing.assert_close(loop.mpo_handle_distance(), torch.zeros(2))  # the MPO: the mean of handle points
    far = (loop.points_part0 - loop.handle_center_p[:, None]).norm(dim=-1) > 0.5
    loop.scores.copy_(far.float())
    assert float(loop.concentration().max()) == 0.0
    assert float(loop.mpo_handle_distance().min()) > 0.0


def _mpo_handle_distance_numpy(points, scores, centre, half, delta):
    out = []
    for p, s, c, h in zip(points, scores, centre, half):
        sel = [i for i in range(len(s)) if s[i] >= max(s) - delta]
        mpo = np.mean([p[i] for i in sel], axis=0)
        out.append(np.linalg.norm(np.maximum(np.abs(mpo - c) - h, 0.0)))
    return np.array(out)


def test_mpo_handle_distance_matches_numpy_and_its_edge_cases():
    g = torch.Generator().manual_seed(0)
    points = torch.rand(4, 9, 3, generator=g) - 0.5
    scores = torch.rand(4, 9, generator=g)
    scores[1] = 0.0  # all zero: every point selected (the centroid)
    scores[2] = 0.513  # constant, as the untrained CP's map: the centroid again
    centre = torch.rand(4, 3, generator=g) * 0.2
    half = torch.tensor([[0.1, 0.01, 0.01], [0.0, 0.0, 0.0], [0.02, 0.3, 0.02], [0.0, 0.0, 0.0]])
    got = mpo_handle_distance(points, scores, centre, half, delta=0.1)
    want = _mpo_handle_distance_numpy(points.double().numpy(), scores.double().numpy(), centre.double().numpy(),
                                      half.double().numpy(), 0.1)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    centroid = points[1].mean(0)
    assert got[1].item() == pytest.approx(float((centroid - centre[1]).norm()), abs=1e-6)
    # no box: the centre point; delta 0: the argmax point alone
    top = scores[0].argmax()
    d0 = mpo_handle_distance(points[:1], scores[:1], centre[:1], None, delta=0.0)
    assert d0.item() == pytest.approx(float((points[0, top] - centre[0]).norm()), abs=1e-6)
    # one point: the MPO is that point; inside the box: 0
    one = torch.tensor([[[0.05, 0.0, 0.0]]])
    assert mpo_handle_distance(one, torch.ones(1, 1), torch.zeros(1, 3), torch.tensor([[0.1, 0.1, 0.1]])).item() == 0.0
    assert mpo_handle_distance(one, torch.ones(1, 1), torch.zeros(1, 3)).item() == pytest.approx(0.05)
    with pytest.raises(ValueError, match="no points"):
        mpo_handle_distance(torch.zeros(1, 0, 3), torch.zeros(1, 0), torch.zeros(1, 3))


def test_warp_three_nn_gives_the_torch_interpolation():
    """The Warp three-NN kernel (default) gives the CP output and gradients of a torch topk over
    exact squared distances, and the output of the default torch path (which expands
    |a|^2 + |b|^2 - 2ab: where a coarse point is a fine point its d2 is ~1e-7 instead of 0)."""
    from warp_afford.affordance.predictor import three_nn_torch
    from warp_afford.kernels import three_nn

    def exact_topk(q, r, k):
        return torch.topk(((q[:, :, None] - r[:, None]) ** 2).sum(-1), k, dim=-1, largest=False)

    torch.manual_seed(0)
    model = ContactPredictor(config=ContactPredictorConfig.small())
    assert model.three_nn_fn is three_nn
    exact, default = copy.deepcopy(model), copy.deepcopy(model)
    exact.three_nn_fn, default.three_nn_fn = exact_topk, three_nn_torch
    pts = torch.rand(2, 256, 3)
    out, want = model(pts), exact(pts)
    torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(out, default(pts), rtol=1e-4, atol=1e-5)
    out.sum().backward()
    want.sum().backward()
    for p, q in zip(model.parameters(), exact.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-6)


def test_trainer_precision_option():
    """precision="bf16" autocasts the CP on CUDA only: on the CPU it trains exactly as float32; a bad
    value names itself; the checkpoint records it."""
    with pytest.raises(ValueError, match="precision must be 'fp32' or 'bf16', got 'fp16'"):
        ContactPredictorTrainer(ContactPredictor.small(), precision="fp16")
    pts, dgt = torch.rand(2, 128, 3), torch.rand(2, 128)
    scores = []
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        tr = ContactPredictorTrainer(ContactPredictor.small(), lr=1e-3, rounds=1, objects_per_batch=2,
                                     precision=precision, seed=0)
        tr.update(pts, dgt, torch.tensor([0.5, 0.5]))
        scores.append(tr.predict(pts))
        assert tr.state_dict()["config"]["precision"] == precision
    assert torch.equal(scores[0], scores[1])
