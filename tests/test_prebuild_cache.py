"""train/prebuild_cuda_cache.py: the CUDA cache built on CPU is what Warp looks up on a GPU machine."""

import importlib.util
import json
import os

import pytest
import warp as wp

_HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location(
    "prebuild_cuda_cache", os.path.join(_HERE, "..", "train", "prebuild_cuda_cache.py")
)
pb = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pb)

SCRIPT = '''
import sys
import warp as wp

@wp.kernel
def scale_kernel(a: wp.array(dtype=float), s: float):
    i = wp.tid()  # one thread per element
    a[i] = a[i] * s

@wp.kernel
def fill_kernel(a: wp.array(dtype=float), v: float):
    i, lane = wp.tid()  # one block of lanes per element; lane 0 writes
    if lane == 0:
        a[i] = v

x = wp.full(16, 2.0, dtype=float, device="cpu")
wp.launch(scale_kernel, dim=16, inputs=[x, 3.0], device="cpu")                 # CUDA default: 256
wp.launch(scale_kernel, dim=16, inputs=[x, 0.5], device="cpu", block_dim=64)   # a second variant
wp.launch(scale_kernel, dim=16, inputs=[x, 1.0], device="cpu")                 # seen: not rebuilt
wp.launch_tiled(fill_kernel, dim=[16], inputs=[x, 7.0], device="cpu", block_dim=32)
assert float(x.numpy()[0]) == 7.0
sys.exit(int(sys.argv[1]) if len(sys.argv) > 1 else 0)
'''


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("prebuild")
    script = d / "launches.py"
    script.write_text(SCRIPT)
    out = d / "out"
    manifest = pb.build(str(out), [str(script)], arch=90, part_mib=0.01)
    return d, out, manifest


def test_build_records_each_cuda_block_size_once_and_compiles_a_cubin(built):
    _, out, m = built
    assert m["warp_version"] == wp.__version__ and m["arch"] == 90
    rows = m["modules"]
    assert [r["block_dim"] for r in rows] == [256, 64, 32], rows  # the launches' CUDA block sizes, no repeat
    assert all("error" not in r for r in rows), rows
    mod = wp._src.context.get_module("__main__")
    for r in rows:
        assert r["ident"] == mod.get_module_identifier(r["block_dim"])  # the name Warp looks up on a GPU
        assert r["file"] == f"{r['ident']}.sm90.cubin"
    assert len({r["ident"] for r in rows}) == 3
    assert sorted(os.listdir(out)) == [pb.MANIFEST] + m["parts"]  # only what travels
    on_disk = json.loads((out / pb.MANIFEST).read_text())
    assert on_disk["parts"] == m["parts"] and len(m["parts"]) > 1  # 10 KiB parts: several


def test_loaded_cache_is_a_hit_for_warps_own_compile(built, tmp_path):
    _, out, m = built
    cache = tmp_path / "kernel_cache"
    names = pb.load(str(out), cache_dir=str(cache))
    assert len(names) == 2 * len(m["modules"])  # a cubin and a meta per variant, not the .cu source
    for r in m["modules"]:
        with open(cache / r["ident"] / r["file"], "rb") as f:
            assert f.read(4) == b"\x7fELF"  # a real device binary
    mod = wp._src.context.get_module("__main__")
    for r in m["modules"]:
        bd = r["block_dim"]
        mod.get_module_hash(bd)
        # Warp's compile step for this variant (what Module.load runs on an sm_90 device) finds it cached
        compiled = mod._compile(
            None, str(cache / r["ident"]), r["file"], 90, use_ptx=False, options=mod.resolved_options[bd]
        )
        assert compiled is False, r
    assert pb.load(str(out), cache_dir=str(cache)) == []  # a second load keeps what is there


def test_load_refuses_another_warp_version_and_a_missing_part(built, tmp_path):
    _, out, m = built
    bad = tmp_path / "bad"
    bad.mkdir()
    for p in m["parts"]:
        (bad / p).write_bytes((out / p).read_bytes())
    other = dict(m, warp_version="0.0.1")
    (bad / pb.MANIFEST).write_text(json.dumps(other))
    with pytest.raises(SystemExit, match=r"built with Warp 0\.0\.1 but this is Warp"):
        pb.load(str(bad), cache_dir=str(tmp_path / "c1"))
    (bad / pb.MANIFEST).write_text(json.dumps(m))
    (bad / m["parts"][1]).unlink()
    with pytest.raises(SystemExit, match=m["parts"][1]):
        pb.load(str(bad), cache_dir=str(tmp_path / "c2"))
    with pytest.raises(SystemExit, match="warpcache.json not found"):
        pb.load(str(tmp_path), cache_dir=str(tmp_path / "c3"))


def test_build_refuses_a_failing_command_and_a_missing_script(built, tmp_path):
    d, _, _ = built
    with pytest.raises(SystemExit, match="exited with status 3"):
        pb.build(str(tmp_path / "o1"), [str(d / "launches.py"), "3"], part_mib=1)
    with pytest.raises(SystemExit, match="nope.py"):
        pb.build(str(tmp_path / "o2"), [str(tmp_path / "nope.py")])
    with pytest.raises(SystemExit, match="part-mib must be positive, got 0"):
        pb.build(str(tmp_path / "o3"), [str(d / "launches.py")], part_mib=0)


PROJECT_SCRIPT = '''
import torch
from warp_afford.kernels import dynamic_ground_truth, farthest_point_sample

g = torch.Generator().manual_seed(0)
farthest_point_sample(torch.rand(2, 100, 3, generator=g), 8)    # CUDA: 512 threads per cloud
farthest_point_sample(torch.rand(1, 9000, 3, generator=g), 8)   # CUDA: 1024 (N > 8192)
pts = torch.rand(1, 50, 3, generator=g)
dynamic_ground_truth(pts, pts[:, :5].contiguous(), torch.tensor([5], dtype=torch.int32), 0.1)  # CUDA: 256
'''


def test_project_launchers_record_their_cuda_block_size_not_the_cpu_one(tmp_path):
    """warp-afford's launchers run one thread per block on the CPU; the cache is built for the CUDA size."""
    first, script = tmp_path / "launches.py", tmp_path / "project.py"
    first.write_text(SCRIPT)
    script.write_text(PROJECT_SCRIPT)
    pb.build(str(tmp_path / "out"), [str(first)], arch=90, part_mib=1)
    m = pb.build(str(tmp_path / "out"), [str(script)], arch=90, part_mib=1)  # adds to the first build
    got = [(r["module"], r["block_dim"]) for r in m["modules"]]
    assert got == [("__main__", 256), ("__main__", 64), ("__main__", 32), ("warp_afford.kernels.fps", 512),
                   ("warp_afford.kernels.fps", 1024), ("warp_afford.kernels.dgt", 256)]
    assert m["commands"] == [[str(first)], [str(script)]]
    assert len(pb.load(str(tmp_path / "out"), cache_dir=str(tmp_path / "cache"))) == 2 * len(got)
    for r in m["modules"][3:]:
        assert "error" not in r, r
        assert r["ident"] == wp._src.context.get_module(r["module"]).get_module_identifier(r["block_dim"])
    from warp_afford.kernels import _util

    assert _util.CPU_LAUNCH_CUDA_BLOCK == []  # popped after every launch
