"""Benchmark of the Warp kernels in ``warp_afford.kernels`` (GPU; ``--device cpu --small`` smoke run).

Measures, per case: the launcher's time per call (torch CUDA events around ``--iters`` calls
after ``--warmup`` calls, i.e. GPU time including any launch gaps) and, on CUDA, the summed time
of the Warp kernels of one call (``wp.timing_begin(TIMING_KERNEL)``), against references:

- DGT (brute force) vs a ``torch.cdist`` reference (chunked over objects), with the max abs
  difference of the scores;
- FPS at block sizes 256/512/1024 on CUDA vs a vectorised torch greedy loop;
- contact-buffer insert;
- ray casting (2 part meshes per env, poses applied per ray) vs raw ``wp.mesh_query_ray``
  throughput on the same meshes and rays in the same run, plus back-projection and sampling.

Prints a table and writes JSON to ``--out``.

    python train/bench_kernels.py --out runs/bench_kernels.json
    python train/bench_kernels.py --device cpu --small --out /tmp/bench.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch
import trimesh
import warp as wp

import warp_afford.kernels as K
from warp_afford.clouds import CH_AFFORDANCE


def sync(dev: torch.device):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    wp.synchronize()


def time_call(fn, dev: torch.device, iters: int, warmup: int) -> float:
    """Mean milliseconds per call."""
    for _ in range(warmup):
        fn()
    sync(dev)
    if dev.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        for _ in range(iters):
            fn()
        end.record()
        end.synchronize()
        return start.elapsed_time(end) / iters
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    sync(dev)
    return (time.perf_counter() - t0) * 1e3 / iters


def kernel_time(fn, dev: torch.device, reps: int = 5) -> float | None:
    """Summed Warp kernel time of one call [ms] (CUDA only), averaged over ``reps`` calls."""
    if dev.type != "cuda":
        return None
    sync(dev)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(reps):
        fn()
    results = wp.timing_end()
    return sum(r.elapsed for r in results) / reps


# ------------------------------------------------------------------------------------------------
# References
# ------------------------------------------------------------------------------------------------


def dgt_cdist(points, buffer, counts, radius, eps=1e-6, chunk=None, mask=None):
    """torch reference of eq. 1 (per-object max), chunked over objects to bound memory."""
    Kn, N, _ = points.shape
    L = buffer.shape[1]
    chunk = chunk or max(1, int(2e9 // (N * L * 4)))
    out = torch.empty((Kn, N), device=points.device)
    slot_ok = torch.arange(L, device=points.device)[None, :] < counts[:, None].long()  # [K, L]
    for k0 in range(0, Kn, chunk):
        k1 = min(Kn, k0 + chunk)
        d = torch.cdist(points[k0:k1], buffer[k0:k1])  # [k, N, L]
        c = ((d < radius) & slot_ok[k0:k1, None, :]).sum(-1).float()
        if mask is not None:
            c = c * mask[k0:k1]
        out[k0:k1] = c / (c.max(dim=1, keepdim=True).values + eps)
    return out


def fps_torch(points, num_samples):
    """Vectorised greedy FPS (start 0) in torch, reference for speed."""
    B, N, _ = points.shape
    idx = torch.zeros((B, num_samples), dtype=torch.long, device=points.device)
    dist = torch.full((B, N), float("inf"), device=points.device)
    cur = torch.zeros(B, dtype=torch.long, device=points.device)
    ar = torch.arange(B, device=points.device)
    for j in range(1, num_samples):
        p = points[ar, cur]
        dist = torch.minimum(dist, ((points - p[:, None]) ** 2).sum(-1))
        cur = dist.argmax(1)
        idx[:, j] = cur
    return idx


@wp.kernel
def _raw_ray_kernel(
    mesh_ids: wp.array(dtype=wp.uint64),  # [E] one mesh per env
    origins: wp.array2d(dtype=wp.vec3),  # [E, R] world
    dirs: wp.array2d(dtype=wp.vec3),  # [E, R]
    max_t: float,
    out_t: wp.array2d(dtype=wp.float32),  # [E, R]
):
    # Thread (e, r): one raw mesh_query_ray of ray r against env e's mesh (mesh frame = world).
    e, r = wp.tid()
    q = wp.mesh_query_ray(mesh_ids[e], origins[e, r], dirs[e, r], max_t)
    t = float(0.0)
    if q.result:
        t = q.t
    out_t[e, r] = t


# ------------------------------------------------------------------------------------------------
# Correctness on the device: every kernel against its CPU Warp result (or a torch reference)
# ------------------------------------------------------------------------------------------------


def run_checks(dev) -> list[dict]:
    cpu = torch.device("cpu")
    out = []

    def check(name, ok, detail=""):
        out.append(dict(check=name, ok=bool(ok), detail=detail))
        print(f"[check] {'PASS' if ok else 'FAIL'} {name} {detail}")

    g = torch.Generator().manual_seed(10)
    # DGT vs torch (cdist) and vs CPU Warp, with a mask
    pts = torch.rand((44, 2048, 3), generator=g) * 0.6 - 0.3
    buf = torch.randn((44, 512, 3), generator=g) * 0.1
    cnt = torch.randint(0, 513, (44,), generator=g, dtype=torch.int32)
    cnt[:2] = torch.tensor([0, 1])
    mask = torch.rand((44, 2048), generator=g) < 0.8
    a = K.dynamic_ground_truth(pts.to(dev), buf.to(dev), cnt.to(dev), 0.1, mask=mask.to(dev)).cpu()
    b = K.dynamic_ground_truth(pts, buf, cnt, 0.1, mask=mask)
    r = dgt_cdist(pts.to(dev), buf.to(dev), cnt.to(dev), 0.1, mask=mask.to(dev)).cpu()
    bad = ((a - b).abs() > 1e-6).float().mean().item()
    check("dynamic_ground_truth device==cpu", bad < 1e-4, f"mismatch fraction {bad:.2e}")
    bad_r = ((a - r).abs() > 1e-5).float().mean().item()  # cdist rounds differently at |p - q| ~ r
    check("dynamic_ground_truth vs torch.cdist", bad_r < 1e-3 and bool((a[0] == 0).all()),
          f"mismatch fraction {bad_r:.2e}, max diff {float((a - r).abs().max()):.2e}")
    # FPS on an integer grid (exact distances, ties) and ragged counts
    grid = torch.stack(torch.meshgrid(torch.arange(16), torch.arange(16), torch.arange(8), indexing="ij"), -1)
    grid = grid.reshape(1, -1, 3).float().repeat(4, 1, 1)
    vc = torch.tensor([2048, 100, 1, 0], dtype=torch.int32)
    ib, mb = K.farthest_point_sample(grid, 300, start=7, valid_counts=vc, return_mask=True)
    try:
        ia, ma = K.farthest_point_sample(grid.to(dev), 300, start=7, valid_counts=vc.to(dev), return_mask=True)
        check("fps device==cpu (ties, ragged)", torch.equal(ia.cpu(), ib) and torch.equal(ma.cpu(), mb))
    except Exception as exc:
        check("fps device==cpu (ties, ragged)", False, repr(exc)[:200])
    rp = torch.randn((8, 4096, 3), generator=g)
    check("fps == torch greedy (random)", torch.equal(K.farthest_point_sample(rp.to(dev), 256).long().cpu(),
                                                      fps_torch(rp.to(dev), 256).cpu()))
    # max-affordance point
    sc = torch.rand((16, 3000), generator=g)
    pv = torch.randn((16, 3000, 3), generator=g)
    va = torch.rand((16, 3000), generator=g) < 0.5
    va[3] = False
    a = K.max_affordance_point(pv.to(dev), sc.to(dev), va.to(dev)).cpu()
    b = K.max_affordance_point(pv, sc, va)
    check("max_affordance_point device==cpu", torch.allclose(a, b, atol=1e-5), f"{float((a - b).abs().max()):.2e}")
    # contact buffer: counts exact; non-full buffers hold the same multiset of records
    ids = torch.randint(0, 64, (5000,), generator=g, dtype=torch.int32)
    ps = torch.randn((5000, 3), generator=g)
    ca, cb_ = K.ContactBuffer(64, 128, device=dev, seed=3), K.ContactBuffer(64, 128, seed=3)
    ca.insert(ids.to(dev), ps.to(dev))
    cb_.insert(ids, ps)
    ok = torch.equal(ca.counts.cpu(), cb_.counts) and torch.equal(ca.num_seen.cpu(), cb_.num_seen)
    same_sets = all(
        torch.equal(ca.records[k, : cb_.counts[k]].cpu().sort(0).values, cb_.records[k, : cb_.counts[k]].sort(0).values)
        for k in range(64) if cb_.num_seen[k] <= 128)
    check("contact_buffer counts / records", ok and same_sets)
    # ray casting, back-projection, sampling
    parts, _ = make_meshes(3, 3)
    rays_c = K.pinhole_rays(64, 48, 50.0, 50.0, 32.0, 24.0)
    cam = torch.from_numpy(K.look_at_pose((-1.2, 0.0, 0.8), (0.0, 0.0, 0.5))).expand(5, 1, 7).contiguous()
    oid = torch.tensor([0, 1, 2, 0, 1], dtype=torch.int32)
    pose = torch.tensor([0, 0, 0, 0, 0, 0, 1.0]).expand(5, 2, 7).contiguous().clone()
    pose[3, 1, 1] = 0.2
    res = {}
    for d in (dev, cpu):
        m = K.PartMeshes(parts, device=d)
        res[d.type] = K.raycast_point_cloud(m, oid.to(d), pose.to(d), cam.to(d), rays_c.to(d), capacity=4096,
                                            num_points=512, method="fps")
        res[d.type + "_dl"] = K.raycast_depth_labels(m, oid.to(d), pose.to(d), cam.to(d), rays_c.to(d))
    lab_eq = (res[dev.type + "_dl"][1].cpu() == res["cpu_dl"][1]).float().mean().item()
    check("raycast labels device==cpu", lab_eq > 0.999, f"equal fraction {lab_eq:.5f}")
    check("raycast cloud counts device==cpu", torch.equal(res[dev.type]["counts"].cpu(), res["cpu"]["counts"]))
    # extract_contacts on synthetic arrays: same counts and point sets
    C = 4000
    role = torch.tensor([1, 2, 3, 1, 2, 0], dtype=torch.int32)
    sbody = torch.tensor([0, 1, 2, 3, 4, -1], dtype=torch.int32)
    sworld = torch.tensor([0, 0, 0, 1, 1, -1], dtype=torch.int32)
    q = torch.nn.functional.normalize(torch.randn((5, 4), generator=g), dim=1)
    bq = torch.cat([torch.randn((5, 3), generator=g), q], 1)
    pairs = torch.randint(0, 6, (C, 2), generator=g, dtype=torch.int32)
    nrm = torch.nn.functional.normalize(torch.randn((C, 3), generator=g), dim=1)
    fields = dict(rigid_contact_count=torch.tensor([C], dtype=torch.int32), rigid_contact_shape0=pairs[:, 0].clone(),
                  rigid_contact_shape1=pairs[:, 1].clone(), rigid_contact_point0=torch.randn((C, 3), generator=g),
                  rigid_contact_point1=torch.randn((C, 3), generator=g), rigid_contact_normal=nrm)
    from types import SimpleNamespace

    outs = {}
    for d in (dev, cpu):
        c = SimpleNamespace(**{k: v.to(d) for k, v in fields.items()})
        outs[d.type] = K.extract_contacts(c, role.to(d), sbody.to(d), sworld.to(d), bq.to(d),
                                          torch.tensor([1, 4], dtype=torch.int32, device=d),
                                          torch.tensor([0, 1], dtype=torch.int32, device=d), capacity=4096)
    a, b = outs[dev.type], outs["cpu"]
    ok = torch.equal(a["counts"].cpu(), b["counts"])
    for w in range(2):
        n = int(b["counts"][w])
        pa, pb = a["points"][w, :n].cpu().sort(0).values, b["points"][w, :n].sort(0).values
        ok = ok and torch.allclose(pa, pb, atol=1e-5)
    check("extract_contacts device==cpu", ok, f"counts {b['counts'].tolist()}")
    return out


# ------------------------------------------------------------------------------------------------
# Cases
# ------------------------------------------------------------------------------------------------


def bench_dgt(dev, cfgs, iters, warmup, rows):
    g = torch.Generator(device="cpu").manual_seed(0)
    for Kn, N, L in cfgs:
        pts = (torch.rand((Kn, N, 3), generator=g) * 0.6 - 0.3).to(dev)
        buf = (torch.randn((Kn, L, 3), generator=g) * 0.1).to(dev)
        counts = torch.randint(0, L + 1, (Kn,), generator=g, dtype=torch.int32).to(dev)
        counts[0] = L
        ref = dgt_cdist(pts, buf, counts, 0.1)
        fn = lambda: K.dynamic_ground_truth(pts, buf, counts, 0.1)  # noqa: E731
        t_ref = time_call(lambda: dgt_cdist(pts, buf, counts, 0.1), dev, max(1, iters // 4), 1)
        rows.append(dict(case="dgt_torch_cdist", size=f"K={Kn} N={N} L={L}", ms=t_ref, kernel_ms=None))
        err = float((fn() - ref).abs().max())
        ms = time_call(fn, dev, iters, warmup)
        rows.append(dict(case="dgt_bruteforce", size=f"K={Kn} N={N} L={L}", ms=ms, kernel_ms=kernel_time(fn, dev),
                         speedup_vs_cdist=t_ref / ms, max_abs_err=err))


def bench_fps(dev, cfgs, iters, warmup, rows):
    g = torch.Generator(device="cpu").manual_seed(1)
    for B, N, S in cfgs:
        pts = torch.randn((B, N, 3), generator=g).to(dev)
        t_ref = time_call(lambda: fps_torch(pts, S), dev, 1, 1)
        ref = fps_torch(pts, S)
        for bd in (256, 512, 1024) if dev.type == "cuda" else (None,):
            fn = lambda bd=bd: K.farthest_point_sample(pts, S, block_dim=bd)  # noqa: E731
            try:
                ms = time_call(fn, dev, iters, warmup)
            except Exception as exc:  # keep benchmarking the other block sizes
                rows.append(dict(case=f"fps_block{bd or 1}", size=f"B={B} N={N} S={S}", ms=float("nan"),
                                 kernel_ms=None, error=repr(exc)[:200]))
                continue
            same = bool(torch.equal(fn().long(), ref))
            rows.append(dict(case=f"fps_block{bd or 1}", size=f"B={B} N={N} S={S}", ms=ms,
                             kernel_ms=kernel_time(fn, dev, reps=2), torch_loop_ms=t_ref, speedup_vs_torch=t_ref / ms,
                             equal_to_torch=same))


def bench_three_nn(dev, cfgs, iters, warmup, rows):
    """The CP's feature-propagation neighbours: Warp three_nn vs the torch distance matrix + topk."""
    from warp_afford.affordance.predictor import three_nn_torch

    g = torch.Generator(device="cpu").manual_seed(3)
    for B, N, S in cfgs:
        fine = torch.rand((B, N, 3), generator=g).to(dev)
        coarse = torch.rand((B, S, 3), generator=g).to(dev)
        t_ref = time_call(lambda: three_nn_torch(fine, coarse, 3), dev, iters, warmup)
        fn = lambda: K.three_nn(fine, coarse, 3)  # noqa: E731
        ms = time_call(fn, dev, iters, warmup)
        (d_w, i_w), (d_t, i_t) = fn(), three_nn_torch(fine, coarse, 3)
        # The torch reference expands |a - b|^2 (cancellation: near-ties may swap); Warp sums exact
        # squared differences. Agreement of the neighbour sets, and the squared-distance gap.
        same = (i_w.long().sort(-1).values == i_t.sort(-1).values).all(-1).float().mean().item()
        rows.append(dict(case="three_nn", size=f"B={B} N={N} S={S}", ms=ms, kernel_ms=kernel_time(fn, dev),
                         torch_topk_ms=t_ref, speedup_vs_torch=t_ref / ms, same_neighbour_sets=round(same, 5),
                         d2_max_abs_diff=(d_w - d_t).abs().max().item()))


def bench_buffer(dev, cfgs, iters, warmup, rows):
    g = torch.Generator(device="cpu").manual_seed(2)
    for Kn, L, M in cfgs:
        cb = K.ContactBuffer(Kn, L, device=dev, seed=0)
        ids = torch.randint(0, Kn, (M,), generator=g, dtype=torch.int32).to(dev)
        pos = torch.randn((M, 3), generator=g).to(dev)
        valid = (torch.rand((M,), generator=g) < 0.5).to(dev)
        fn = lambda: cb.insert(ids, pos, valid)  # noqa: E731
        ms = time_call(fn, dev, iters, warmup)
        rows.append(dict(case="buffer_insert", size=f"K={Kn} L={L} M={M}", ms=ms, kernel_ms=kernel_time(fn, dev),
                         records_per_s=M / ms * 1e3))


def make_meshes(num_objects, subdiv):
    parts, raw = [], []
    for k in range(num_objects):
        s = 1.0 + 0.01 * k
        base = trimesh.creation.icosphere(subdivisions=subdiv, radius=0.3 * s)
        base.apply_translation((0.0, 0.0, 0.5))
        door = trimesh.creation.icosphere(subdivisions=max(1, subdiv - 1), radius=0.12 * s)
        door.apply_translation((-0.35, 0.1, 0.5))
        parts.append([base, door])
        raw.append(base)
    return parts, raw


def bench_raycast(dev, E, Kn, H, W, subdiv, cap, Npts, iters, warmup, rows):
    parts, _ = make_meshes(Kn, subdiv)
    meshes = K.PartMeshes(parts, device=dev)
    rays = K.pinhole_rays(W, H, fx=0.9 * W, fy=0.9 * W, cx=W / 2, cy=H / 2, device=dev)
    cam = torch.from_numpy(K.look_at_pose((-1.2, 0.0, 0.8), (0.0, 0.0, 0.5)))
    cams = cam.expand(E, 1, 7).contiguous().to(dev)
    ids = (torch.arange(E) % Kn).to(torch.int32).to(dev)
    ident = torch.tensor([0, 0, 0, 0, 0, 0, 1.0])
    poses = ident.expand(E, 2, 7).contiguous().to(dev)
    nrays = E * H * W
    ntri = sum(len(p[0].faces) + len(p[1].faces) for p in parts) / Kn

    fn = lambda: K.raycast_depth_labels(meshes, ids, poses, cams, rays)  # noqa: E731
    ms = time_call(fn, dev, iters, warmup)
    depth, labels = fn()
    hit = float((labels > 0).float().mean())
    rows.append(dict(case="raycast_2parts", size=f"E={E} {H}x{W} tris/obj={ntri:.0f}", ms=ms,
                     kernel_ms=kernel_time(fn, dev), rays_per_s=nrays / ms * 1e3,
                     mesh_queries_per_s=2 * nrays / ms * 1e3, hit_fraction=hit))

    # raw mesh_query_ray on the base meshes with the same world rays (one query per ray)
    C = cam.numpy()
    x, y, z, w_ = C[3:].astype(np.float64)
    Rm = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w_), 2 * (x * z + y * w_)],
                   [2 * (x * y + z * w_), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w_)],
                   [2 * (x * z - y * w_), 2 * (y * z + x * w_), 1 - 2 * (x * x + y * y)]])
    d_w = (rays[:, :, 1].reshape(-1, 3).cpu().numpy() @ Rm.T).astype(np.float32)
    origins = torch.from_numpy(np.broadcast_to(C[:3], (E, H * W, 3)).copy()).to(dev)
    dirs = torch.from_numpy(np.broadcast_to(d_w, (E, H * W, 3)).copy()).to(dev)
    base_ids = wp.array(meshes.ids.numpy()[ids.cpu().numpy(), 0], dtype=wp.uint64, device=K._util.wp_device(dev))
    out_t = torch.empty((E, H * W), device=dev)
    o_wp, d_wp, t_wp = (wp.from_torch(origins, dtype=wp.vec3), wp.from_torch(dirs, dtype=wp.vec3),
                        wp.from_torch(out_t))

    def raw():
        K._util.launch(_raw_ray_kernel, (E, H * W), [base_ids, o_wp, d_wp, 10.0, t_wp], dev)

    ms_raw = time_call(raw, dev, iters, warmup)
    rows.append(dict(case="raw_mesh_query_ray", size=f"E={E} {H}x{W} (base mesh only)", ms=ms_raw,
                     kernel_ms=kernel_time(raw, dev), rays_per_s=nrays / ms_raw * 1e3))

    bp = lambda: K.backproject(depth, labels, rays, cams, cap)  # noqa: E731
    ms_bp = time_call(bp, dev, iters, warmup)
    rows.append(dict(case="backproject_compact", size=f"E={E} {H}x{W} cap={cap}", ms=ms_bp,
                     kernel_ms=kernel_time(bp, dev)))
    pts, _, counts = bp()
    for method in ("uniform", "fps"):
        fn_s = lambda m=method: K.sample_cloud(pts, counts, Npts, method=m, seed=1)  # noqa: E731
        n_it = iters if method == "uniform" else max(1, iters // 4)
        ms_s = time_call(fn_s, dev, n_it, min(warmup, n_it))
        rows.append(dict(case=f"sample_cloud_{method}", size=f"E={E} cap={cap} N={Npts}", ms=ms_s,
                         kernel_ms=kernel_time(fn_s, dev, reps=2)))


def bench_transforms(dev, E, Kn, N, iters, warmup, rows):
    g = torch.Generator(device="cpu").manual_seed(3)
    pts = torch.randn((Kn, N, 3), generator=g).to(dev)
    ids = (torch.arange(E) % Kn).to(torch.int32).to(dev)
    q = torch.nn.functional.normalize(torch.randn((E, 4), generator=g), dim=1)
    pose = torch.cat([torch.randn((E, 3), generator=g), q], 1).to(dev)
    fn = lambda: K.transform_points(pts, ids, pose)  # noqa: E731
    ms = time_call(fn, dev, iters, warmup)
    rows.append(dict(case="transform_points", size=f"E={E} N={N}", ms=ms, kernel_ms=kernel_time(fn, dev)))
    sc = torch.rand((E, N), generator=g).to(dev)
    pe = K.transform_points(pts, ids, pose)
    fn2 = lambda: K.max_affordance_point(pe, sc)  # noqa: E731
    ms2 = time_call(fn2, dev, iters, warmup)
    rows.append(dict(case="max_affordance_point", size=f"E={E} N={N}", ms=ms2, kernel_ms=kernel_time(fn2, dev)))


def bench_transfer(dev, E, Kn, N, iters, warmup, rows, cp_small=False, M=512):
    """Ray-cast affordance maps: part-aware score transfer from the per-object canonical scores
    (``--raycast-scores canonical``) vs the Contact Predictor's forward pass on every env's cloud
    (``per_step``, what it replaces), both for one env step. ``M`` canonical points per object
    (``AffordanceCfg.transfer_points``)."""
    from warp_afford.affordance import ContactPredictor

    g = torch.Generator(device="cpu").manual_seed(5)
    ref = torch.rand((Kn, M, 3), generator=g).to(dev)
    ref_part = (torch.rand((Kn, M), generator=g) < 0.4).to(dev)
    ref_scores = torch.rand((Kn, M), generator=g).to(dev)
    ids = (torch.arange(E) % Kn).to(torch.int32).to(dev)
    q = torch.nn.functional.normalize(torch.randn((E, 2, 4), generator=g), dim=-1)
    poses = torch.cat([0.1 * torch.randn((E, 2, 3), generator=g), q], -1).to(dev)
    pts = torch.rand((E, N, 3), generator=g).to(dev)
    is_part = (torch.rand((E, N), generator=g) < 0.4).to(dev)
    out = torch.empty((E, N), device=dev)
    base, part = poses[:, 0].contiguous(), poses[:, 1].contiguous()
    fn = lambda: K.transfer_scores(pts, is_part, ids, base, part, ref, ref_part, ref_scores, out=out)  # noqa: E731
    ms = time_call(fn, dev, iters, warmup)
    cp = (ContactPredictor.small() if cp_small else ContactPredictor()).to(dev).eval()
    chunk = 512

    @torch.no_grad()
    def per_step():
        for i in range(0, E, chunk):
            cp(pts[i : i + chunk])

    ms_cp = time_call(per_step, dev, max(1, iters // 10), 1)
    rows.append(dict(case="transfer_scores", size=f"E={E} N={N} K={Kn} M={M}", ms=ms, kernel_ms=kernel_time(fn, dev),
                     cp_forward_per_env_ms=ms_cp, speedup_vs_cp_per_step=ms_cp / ms))


def bench_policy_cloud(dev, E, Kn, N, F, iters, warmup, rows):
    """The env's per-step cloud: one policy_cloud launch vs the composite it replaced (two
    transform kernels + per-channel strided torch writes into the [E, N + 2F, 6] tensor)."""
    g = torch.Generator(device="cpu").manual_seed(4)
    pts = torch.randn((Kn, N, 3), generator=g).to(dev)
    part = (torch.rand((Kn, N), generator=g) > 0.5).to(torch.int32).to(dev)
    ids = (torch.arange(E) % Kn).to(torch.int32).to(dev)

    def poses(n):
        q = torch.nn.functional.normalize(torch.randn((n, 4), generator=g), dim=1)
        return torch.cat([torch.randn((n, 3), generator=g), q], 1)

    part_poses = poses(E * 2).reshape(E, 2, 7).to(dev)
    fposes = poses(E * 2).reshape(E, 2, 7).to(dev)
    frame = poses(E).to(dev)
    loc = (torch.randn((2, F, 3), generator=g) * 0.01).to(dev)
    aff = torch.rand((E, N), generator=g).to(dev)
    mask = part[ids.long()].float()
    out = torch.empty((E, N + 2 * F, 6), device=dev)
    xyz = torch.empty((E, N, 3), device=dev)

    def fused(tpp=None):
        K.policy_cloud(loc, fposes, points=pts, point_part=part, object_ids=ids, part_poses_world=part_poses,
                       affordance=aff, frame_pose_world=frame, out=out, threads_per_point=tpp)

    def composite():
        out[:, :N, :3] = K.transform_points_by_part(pts, part, ids, part_poses, out=xyz, frame_pose_world=frame)
        out[:, :N, 3] = mask
        out[:, N:, :3] = K.finger_points(loc, fposes, frame_pose_world=frame)
        out[:, :N, CH_AFFORDANCE] = aff
        out[:, N:, 3:5] = 0.0
        out[:, :N, 5] = 0.0
        out[:, N:, 5] = 1.0

    composite()
    ref = out.clone()
    ms_c = time_call(composite, dev, iters, warmup)
    gb = (out.numel() + aff.numel()) * 4 / 1e9  # the cloud written + the affordance read
    # every thread layout (same values; POLICY_CLOUD_THREADS_PER_POINT is the env's choice)
    for tpp in (1, 2, "tile"):
        out.fill_(float("nan"))
        fused(tpp)
        err = float((out - ref).abs().max())
        ms_f = time_call(lambda: fused(tpp), dev, iters, warmup)  # noqa: B023
        k_ms = kernel_time(lambda: fused(tpp), dev)  # noqa: B023
        rows.append(dict(case=f"policy_cloud_tpp{tpp}", size=f"E={E} N={N} F={F}", ms=ms_f, kernel_ms=k_ms,
                         composite_ms=ms_c, speedup_vs_composite=ms_c / ms_f, gb=gb,
                         gb_per_s=None if k_ms is None else gb / (k_ms / 1e3),
                         default=tpp == K.pointcloud.POLICY_CLOUD_THREADS_PER_POINT, max_abs_err=err))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--small", action="store_true", help="tiny sizes (CPU smoke run)")
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--out", default=None, help="JSON output path")
    ap.add_argument("--check", action="store_true", help="also compare every kernel on --device with CPU Warp")
    ap.add_argument("--only", default=None, help="comma list of benchmark groups: dgt,fps,three_nn,buffer,raycast,transforms,transfer,cloud")
    args = ap.parse_args()
    dev = torch.device(args.device)
    wp.init()
    checks = run_checks(dev) if args.check else []
    groups = {"dgt", "fps", "three_nn", "buffer", "raycast", "transforms", "transfer", "cloud"}
    only = set(args.only.split(",")) if args.only else groups
    if only - groups:
        ap.error(f"--only: unknown group(s) {sorted(only - groups)}; choose from {','.join(sorted(groups))}")
    if dev.type == "cpu" and not args.small:
        print("[bench_kernels] no GPU in use: running the --small sizes (CPU Warp; the figures mean nothing)", flush=True)
        args.small = True
    iters = args.iters or (3 if args.small else 50)
    rows: list[dict] = []
    w = args.warmup

    def guarded(name, fn, *a, **kw):
        if name not in only:
            return
        try:
            fn(*a, **kw)
        except Exception as exc:  # report and go on with the other groups
            print(f"[bench] {name} failed: {exc!r}")
            rows.append(dict(case=f"{name}_FAILED", size="-", ms=float("nan"), kernel_ms=None, error=repr(exc)[:300]))

    if args.small:
        guarded("dgt", bench_dgt, dev, [(4, 256, 32), (8, 256, 64)], iters, w, rows)
        guarded("fps", bench_fps, dev, [(2, 512, 64)], iters, w, rows)
        guarded("three_nn", bench_three_nn, dev, [(2, 256, 64)], iters, w, rows)
        guarded("buffer", bench_buffer, dev, [(4, 32, 64)], iters, w, rows)
        guarded("raycast", bench_raycast, dev, E=2, Kn=2, H=16, W=16, subdiv=2, cap=256, Npts=64, iters=iters,
                warmup=w, rows=rows)
        guarded("transforms", bench_transforms, dev, E=4, Kn=2, N=256, iters=iters, warmup=w, rows=rows)
        guarded("transfer", bench_transfer, dev, E=4, Kn=2, N=256, iters=iters, warmup=w, rows=rows, cp_small=True, M=64)
        guarded("cloud", bench_policy_cloud, dev, E=4, Kn=2, N=256, F=8, iters=iters, warmup=w, rows=rows)
    else:
        guarded("dgt", bench_dgt, dev, [(44, 8192, 512), (1024, 8192, 512), (44, 8192, 4096), (44, 8192, 16384)],
                iters, w, rows)
        guarded("fps", bench_fps, dev, [(352, 8192, 2048), (352, 16384, 2048)], max(2, iters // 10), 1, rows)
        # the CP's four FP levels for a 22-object minibatch (2048-point clouds: 1024/256/64/16 centroids)
        guarded("three_nn", bench_three_nn, dev, [(22, 2048, 1024), (22, 1024, 256), (22, 256, 64), (44, 2048, 1024)],
                iters, w, rows)
        guarded("buffer", bench_buffer, dev, [(44, 512, 352 * 8), (1024, 2048, 8192 * 8)], iters, w, rows)
        guarded("raycast", bench_raycast, dev, E=4096, Kn=44, H=128, W=128, subdiv=5, cap=16384, Npts=2048,
                iters=iters, warmup=w, rows=rows)
        guarded("transforms", bench_transforms, dev, E=352, Kn=44, N=8192, iters=iters, warmup=w, rows=rows)
        for m in (512, 2048):
            guarded("transfer", bench_transfer, dev, E=4092, Kn=44, N=2048, iters=iters, warmup=w, rows=rows, M=m)
        guarded("cloud", bench_policy_cloud, dev, E=16368, Kn=44, N=2048, F=32, iters=iters, warmup=w, rows=rows)

    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu"
    print(f"\nwarp-afford kernels on {dev} ({name}), warp {wp.__version__}, torch {torch.__version__}")
    print(f"{'case':<24} {'size':<36} {'ms/call':>10} {'kernel ms':>10}  extra")
    for r in rows:
        extra = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()
                          if k not in ("case", "size", "ms", "kernel_ms"))
        km = "-" if r["kernel_ms"] is None else f"{r['kernel_ms']:.4f}"
        print(f"{r['case']:<24} {r['size']:<36} {r['ms']:>10.4f} {km:>10}  {extra}")
    if args.out:
        import os

        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump({"device": str(dev), "device_name": name, "warp": wp.__version__, "torch": torch.__version__,
                       "small": args.small, "iters": iters, "results": rows,
                       "checks": checks}, f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
