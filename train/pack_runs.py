"""Carry training runs from one device machine to the next: every run's newest checkpoint, its
TensorBoard logs and run info, as a few numbered parts small enough for the device's transfer limits
(a call returns at most 8 files of 16 MiB; a call carries at most 64 MiB). The parts live outside
git, so they outlast a developer session only where that machine's files are kept (see
``docs/results/README.md``, "Next GPU session", step 5).

    python train/pack_runs.py save RUNS_DIR OUT_DIR [--part-mib 15.5]   # OUT_DIR/runs.part00, part01, ...
    python train/pack_runs.py load PARTS_DIR RUNS_DIR                   # RUNS_DIR/<run>/latest.pt, logs

A run resumed from the unpacked ``latest.pt`` (``train/run.py --resume``, or ``gpu_evidence.sh train``,
which resumes every run it finds in its RUNS_DIR) continues exactly as from the original: long training
budgets add up over several device leases whose time comes in ten-minute calls.

The checkpoints travel slimmed but lossless: a single-process checkpoint keeps its per-process state
twice (at the top level and as ``ranks[0]``); the copy in ``ranks`` is dropped, and ``AffordRunner.load``
rebuilds it from the top level. Multi-process checkpoints travel whole.
"""

from __future__ import annotations

import argparse
import glob
import io
import os
import re
import sys
import tarfile

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))  # like the other train/ scripts
from warp_afford.parts import join_parts, write_parts  # noqa: E402

PART = "runs.part"


def _slim(path: str) -> bytes:
    d = torch.load(path, weights_only=False, map_location="cpu")
    ranks = d.get("ranks")
    if ranks is not None and len(ranks) == 1 and int(d.get("world_size", 1)) == 1:
        d["ranks"] = None  # == the top-level env / rng / affordance entries
    buf = io.BytesIO()
    torch.save(d, buf)
    return buf.getvalue()


def save(runs_dir: str, out_dir: str, part_mib: float = 15.5) -> list[str]:
    """Pack every ``RUNS_DIR/<run>/latest.pt`` (+ its logs) into ``OUT_DIR/runs.partNN``; returns the parts."""
    if part_mib <= 0:
        raise SystemExit(f"--part-mib must be positive, got {part_mib}")
    runs = sorted(os.path.basename(os.path.dirname(p)) for p in glob.glob(os.path.join(runs_dir, "*", "latest.pt")))
    if not runs:
        raise SystemExit(f"no run with a latest.pt under {runs_dir!r} (expected RUNS_DIR/<run>/latest.pt)")
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w:gz", compresslevel=6) as tar:
        for name in runs:
            src = os.path.join(runs_dir, name)
            data = _slim(os.path.join(src, "latest.pt"))
            info = tarfile.TarInfo(f"{name}/latest.pt")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
            extras = sorted(glob.glob(os.path.join(src, "events.out.tfevents.*")))
            extras += [p for p in (os.path.join(src, "run_info.json"),) if os.path.isfile(p)]
            for p in extras:
                tar.add(p, arcname=f"{name}/{os.path.basename(p)}")
    blob = raw.getvalue()
    parts = write_parts(blob, out_dir, PART, part_mib)
    print(f"packed {len(runs)} runs ({', '.join(runs)}) into {len(parts)} part(s) of <= {part_mib} MiB, "
          f"{len(blob) / 2**20:.1f} MiB in all: {out_dir}")
    return parts


def load(parts_dir: str, runs_dir: str) -> list[str]:
    """Join ``PARTS_DIR/runs.partNN`` and unpack the runs into ``RUNS_DIR``; returns the run names."""
    found = glob.glob(os.path.join(parts_dir, PART + "*"))
    if not found:
        raise SystemExit(f"no {PART}NN files in {parts_dir!r} (written by `pack_runs.py save`)")
    nums = {}
    for p in found:
        m = re.fullmatch(re.escape(PART) + r"(\d+)", os.path.basename(p))
        if m is None:
            raise SystemExit(f"unexpected file {p!r} among the parts")
        nums[int(m.group(1))] = p
    missing = [f"{PART}{i:02d}" for i in range(max(nums) + 1) if i not in nums]
    if missing:
        raise SystemExit(f"parts missing from {parts_dir!r}: {', '.join(missing)}")
    blob = join_parts([nums[i] for i in range(len(nums))])
    try:
        with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
            members = tar.getmembers()
            for m in members:
                if not m.isfile() or m.name.startswith("/") or ".." in m.name.split("/") or m.name.count("/") != 1:
                    raise SystemExit(f"refusing archive member {m.name!r}: expected <run>/<file>")
            os.makedirs(runs_dir, exist_ok=True)
            tar.extractall(runs_dir, members=members)
    except (tarfile.TarError, EOFError, OSError) as e:
        raise SystemExit(f"the parts in {parts_dir!r} do not form a whole archive (last part missing or cut "
                         f"short?): {e}") from e
    runs = sorted({m.name.split("/")[0] for m in members})
    for name in runs:
        ck = os.path.join(runs_dir, name, "latest.pt")
        it = torch.load(ck, weights_only=False, map_location="cpu")["iter"]
        print(f"{ck}: iteration {it}")
    return runs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save", help="pack RUNS_DIR's runs into OUT_DIR/runs.partNN")
    s.add_argument("runs_dir")
    s.add_argument("out_dir")
    s.add_argument("--part-mib", type=float, default=15.5, help="largest part (the device returns <= 16 MiB a file)")
    ld = sub.add_parser("load", help="unpack PARTS_DIR/runs.partNN into RUNS_DIR")
    ld.add_argument("parts_dir")
    ld.add_argument("runs_dir")
    a = p.parse_args(argv)
    if a.cmd == "save":
        return save(a.runs_dir, a.out_dir, a.part_mib)
    return load(a.parts_dir, a.runs_dir)


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
