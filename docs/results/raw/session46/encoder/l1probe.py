"""Probe (session 46): variants of the compiled encoder's per-point block, fwd+bwd time at B x 2112."""
import sys,types,os,time,torch,warp_afford
try:
    import rsl_rl  # noqa
except ImportError:
    pkg=types.ModuleType("warp_afford.models");pkg.__path__=[os.path.join(os.path.dirname(warp_afford.__file__),"models")];sys.modules["warp_afford.models"]=pkg
from warp_afford.models import pointnet as pn
F=torch.nn.functional
dev=sys.argv[2] if len(sys.argv)>2 else "cuda"
B=int(sys.argv[1]) if len(sys.argv)>1 else 8184
P=int(sys.argv[3]) if len(sys.argv)>3 else 2112
def l1_bcast(lin, h):  # b + sum_c x_c W[:,c] as a broadcast reduction over the 9 inputs
    return (h.unsqueeze(-1)*lin.weight.t().to(h.dtype)).sum(-2)+lin.bias.to(h.dtype)
class MeanHalf(torch.autograd.Function):
    """relu(z).mean over points, z = h W^T + b given (computed without a gradient, shared GEMM)."""
    @staticmethod
    def forward(ctx, h, w, b, z):
        ctx.save_for_backward(h, w, z)
        return torch.relu(z).mean(-2)
    @staticmethod
    def backward(ctx, g):
        h, w, z = ctx.saved_tensors
        gz = (z > 0).to(h.dtype) * (g / z.shape[-2]).unsqueeze(-2).to(h.dtype)  # [B, P, k]
        gw = gz.flatten(0, 1).t() @ h.flatten(0, 1)
        return gz @ w.to(h.dtype), gw.to(w.dtype), gz.sum((0, 1)).to(w.dtype), None
def make(e, mode, bcast, lp):
    def l1(lin, act, p):
        return torch.relu(l1_bcast(lin, p.to(lp))) if bcast else act(lin(p))
    def pooled(points):
        p=pn._centre_xyz(points)
        lin1,act1,lin2,act2=list(e.point_mlp)
        h=l1(lin1,act1,p)
        k=128
        if mode=="dense":
            z=F.linear(h,lin2.weight,lin2.bias)
            return torch.cat([torch.relu(z[...,:k]).amax(-2), torch.relu(z[...,k:]).mean(-2)],-1)
        if mode=="critical":
            mean_half=torch.relu(F.linear(h,lin2.weight[k:],lin2.bias[k:])).mean(-2)
            with torch.no_grad():
                idx=torch.relu(F.linear(h,lin2.weight[:k],lin2.bias[:k])).argmax(-2)
        else:  # shared: one GEMM for both halves, no gradient; the mean half's backward by hand
            with torch.no_grad():
                z=F.linear(h,lin2.weight,lin2.bias)
                idx=z[...,:k].argmax(-2)
            mean_half=MeanHalf.apply(h,lin2.weight[k:],lin2.bias[k:],z[...,k:])
        xc=torch.gather(p,1,idx.unsqueeze(-1).expand(-1,-1,p.shape[-1]))
        hc=l1(lin1,act1,xc)
        mx=torch.relu((hc.float()*lin2.weight[:k].float()).sum(-1)+lin2.bias[:k].float())
        return torch.cat([mx.to(mean_half.dtype),mean_half],-1)
    return pooled
if dev=="cpu":  # float64 check of every variant against the dense module
    torch.manual_seed(0)
    e=pn.PointNetEncoder(6).double()
    x=torch.randn(B,P,6,dtype=torch.float64)
    w=torch.randn(128,dtype=torch.float64)
    ref=torch.autograd.grad((e(x)*w).sum(),list(e.parameters()))
    for mode in ("dense","critical","shared"):
        for bcast in (False,True):
            f=make(e,mode,bcast,torch.float64)
            g=torch.autograd.grad((e.global_mlp(f(x))*w).sum(),list(e.parameters()))
            err=max(float((a-b).abs().max()/b.abs().max().clamp_min(1e-30)) for a,b in zip(g,ref))
            print(mode,bcast,"max rel grad err",err)
    sys.exit()
torch.manual_seed(0)
x=torch.randn(B,P,6,device="cuda")
e=pn.PointNetEncoder(6,precision="bf16").cuda()
for mode,bcast in (("dense",False),("critical",False),("critical",True),("shared",False),("shared",True),("dense",True)):
    f=torch.compile(make(e,mode,bcast,torch.bfloat16),dynamic=False)
    def run():
        with torch.autocast("cuda",dtype=torch.bfloat16):
            y=e.global_mlp(f(x).float())
        y.sum().backward()
    t0=time.perf_counter();run();torch.cuda.synchronize();fc=time.perf_counter()-t0
    ts=[]
    for _ in range(6):
        torch.cuda.synchronize();t0=time.perf_counter();run();torch.cuda.synchronize();ts.append(time.perf_counter()-t0)
    ts.sort();print(dict(mode=mode,layer1_bcast=bcast,batch=B,first_s=round(fc,1),fwd_bwd_ms=round(1e3*ts[3],2),card=torch.cuda.get_device_name()),flush=True)
