"""How input-dependent the policy's PointNet is at init: per-layer dead units and the share of each
layer's variance that is between clouds, for input transforms of the same observed clouds."""
import copy, json, os, sys
sys.path.insert(0, "/work/main"); sys.path.insert(0, "/work/main/train")
import torch
from eval import build_policy_env, load_checkpoint, split_objects
from warp_afford.tasks import get_task
from warp_afford.models.pointnet import PointNetEncoder, _centre_xyz

ck_path = sys.argv[1]
ck, info = load_checkpoint(ck_path, "cpu")
objs = split_objects(info, get_task(info["task"]).category, "train", ck_path)
env, runner, _ = build_policy_env(ck, info, objs, 1, "cpu", info.get("cloud_mode", "presampled"))
torch.manual_seed(0)
obs = env.reset()
clouds = []
pol = runner.alg.actor
for t in range(6):
    with torch.inference_mode():
        a = pol(obs, stochastic_output=True)
    obs, *_ = env.step(a)
    if t % 2 == 1:
        clouds.append(obs["points"].clone())
X = torch.cat(clouds)  # [N, P, 6]
print("clouds", tuple(X.shape))
C = _centre_xyz(X)  # [N, P, 9]
names = ["xc", "yc", "zc", "mask", "aff", "flag", "mx", "my", "mz"][: C.shape[-1]] if C.shape[-1] == 9 else [f"c{i}" for i in range(C.shape[-1])]
for i, n in enumerate(names):
    c = C[..., i]
    print(f"{n:5s} mean {c.mean():+.3f} std {c.std():.3f} within-cloud std {c.std(1).mean():.3f} between-cloud std of means {c.mean(1).std():.3f}")

def stats(enc, P):
    out = {}
    def hook(name):
        def h(m, i, o):
            o = o.detach().reshape(-1, o.shape[-1]) if o.dim() == 3 else o.detach()
            out[name] = dict(dead=int((o == 0).all(0).sum()), units=int(o.shape[-1]), zero=float((o == 0).float().mean()))
        return h
    hs = [m.register_forward_hook(hook(n)) for n, m in enc.named_modules() if isinstance(m, torch.nn.ReLU)]
    with torch.no_grad():
        f = enc(P)
    for h in hs: h.remove()
    # between-cloud share of the output's variance (per unit, then averaged over live units)
    v = f.var(0)
    live = v > 0
    out["out_between_std_over_absmean"] = float((f.std(0)[live] / (f.abs().mean(0)[live] + 1e-9)).mean())
    # pre-activation of layer 1: within-cloud std vs between-cloud std of the mean, per unit
    pts = _centre_xyz(P) if enc.subtract_mean_coords else P
    z = enc.point_mlp[0](pts)  # [N, P, 256]
    out["l1_within_std"] = float(z.std(1).mean()); out["l1_between_std"] = float(z.mean(1).std(0).mean())
    out["l1_abs_mean"] = float(z.mean((0, 1)).abs().mean())
    z2 = enc.point_mlp[2](enc.point_mlp[1](z))
    out["l2_within_std"] = float(z2.std(1).mean()); out["l2_between_std"] = float(z2.mean(1).std(0).mean())
    out["l2_abs_mean"] = float(z2.mean((0, 1)).abs().mean())
    return out

cfg = dict(point_dims=(256, 256), max_channels=128, global_dims=(256,), output_dim=128, activation="relu", subtract_mean_coords=True)
variants = {"as is": lambda P: P}
mu = X.reshape(-1, X.shape[-1]).mean(0); sd = X.reshape(-1, X.shape[-1]).std(0)
def xyz_scale(s):
    def f(P):
        Q = P.clone(); Q[..., :3] = Q[..., :3] * s; return Q
    return f
variants["xyz x5"] = xyz_scale(5.0)
variants["xyz x10"] = xyz_scale(10.0)
res = {}
for name, tf in variants.items():
    rows = []
    for s in range(3):
        torch.manual_seed(100 + s)
        enc = PointNetEncoder(X.shape[-1], **cfg)
        rows.append(stats(enc, tf(X)))
    res[name] = rows
    r = rows
    print(f"--- {name}")
    for k in r[0]:
        if isinstance(r[0][k], dict):
            print(f"  {k}: dead {[x[k]['dead'] for x in r]}/{r[0][k]['units']} zero share {[round(x[k]['zero'],2) for x in r]}")
        else:
            print(f"  {k}: {[round(x[k], 4) for x in r]}")
# the checkpoint's own encoder
enc = pol.cnns["points"]
print("--- checkpoint encoder (as is)"); print(json.dumps(stats(enc, X), indent=1))
