"""Build Warp's CUDA kernel cache on a machine without a GPU, for a GPU machine that starts cold.

A fresh GPU machine compiles every Warp module the env and the training loop launch (about 220 s of
compile, 117 s of the 4092-env build, on an H100 in session 17) before the first measurement. Those
cubins depend only on the module sources, the Warp version, the block size of each launch and the
target architecture, not on the card, so they can be made here:

    # record what a command launches (it runs on CPU Warp), compiling each module for sm_90 as it appears
    python train/prebuild_cuda_cache.py build OUT_DIR [--arch 90] [--part-mib 8.5] -- \\
        train/run.py --device cpu --num-envs 352 --num-points 2112 --max-iterations 1 ...
    # on the GPU machine, before the first Warp import that compiles (same Warp version)
    python train/prebuild_cuda_cache.py load PARTS_DIR

``build`` runs the command in this process with ``wp.launch`` wrapped. For every launch it notes the
kernel's module and the block size the launch would have on a CUDA device (the one it asks for, else
Warp's CUDA default of 256; a CPU launch runs with 1), takes the module's cache identifier for that
block size (``wp_<module>_<hash>``: what the GPU machine's Warp will look for) and, the first time it
sees an identifier, compiles the module for ``sm_ARCH`` as a cubin into ``<identifier>/``, exactly the
files Warp writes into its kernel cache (``<identifier>.smARCH.cubin`` + ``<identifier>.meta``). A
module that gains kernels or overloads later in the run gets a new identifier and is compiled again,
as the GPU would. The cubins travel as ``warpcache.partNN`` (<= ``--part-mib`` each, small enough to
ride along with the staging parts of a device call) with ``warpcache.json``: the Warp version, the
arch, and each module's identifier, block size and compile time.

warp-afford's own launchers pick their block size by device (1 on the CPU, where Warp runs one
thread per block); they name the CUDA one (``kernels/_util.py``: ``CPU_LAUNCH_CUDA_BLOCK``), which is
the one recorded. Only what the recorded command launches on CPU is built: a module the GPU path launches and the CPU
path does not (graph-only code, a kernel chosen per device, a kernel specialised on a size the command
did not use) is compiled on the GPU as usual; a miss costs only that compile, never a wrong result,
since Warp finds a cubin by the hash of the module's source and options. ``load`` refuses a cache
built for another Warp version (its hashes would never match) and a set with a part missing.

The cubins are built for the CUBIN path (a driver older than Warp's NVRTC, as on the device images of
sessions 7-17: ``CUDA Toolkit 13.4, Driver 13.0``); a machine whose Warp chooses PTX, or another arch,
ignores them and compiles as usual.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import runpy
import shutil
import sys
import tarfile
import tempfile
import time

from warp_afford.parts import join_parts, write_parts

PART = "warpcache.part"
MANIFEST = "warpcache.json"
CUDA_DEFAULT_BLOCK_DIM = 256  # warp._src.context._resolve_launch_block_dim on a CUDA device


class Recorder:
    """Wraps ``wp.launch`` and compiles each new (module, CUDA block size) for ``sm_<arch>``.

    Attributes:
        modules: one dict per compiled identifier (name, block_dim, ident, seconds, files, error).
    """

    def __init__(self, out_dir: str, arch: int, known: dict | None = None):
        self.out_dir = out_dir
        self.arch = int(arch)
        self.known = dict(known or {})  # ident -> row of an earlier build into the same out_dir
        self.modules: list[dict] = []
        self._seen: set[str] = set()
        self._orig = None

    def install(self) -> None:
        import warp as wp
        import warp._src.context as ctx

        self._orig = (ctx.launch, ctx.launch_tiled)
        orig_launch, orig_tiled = self._orig
        recorder = self
        tiled_block_dim: list = []  # the block size a wp.launch_tiled asked for, before CPU resolution

        def launch(kernel, *args, **kwargs):
            result = orig_launch(kernel, *args, **kwargs)
            util = sys.modules.get("warp_afford.kernels._util")
            project = getattr(util, "CPU_LAUNCH_CUDA_BLOCK", None)
            if project:  # a warp-afford launcher that picks its block size by device said the CUDA one
                bd = project[-1]
            elif tiled_block_dim:
                bd = tiled_block_dim[-1]
            else:
                bd = kwargs.get("block_dim")
                if bd is None and len(args) >= 12:  # launch(kernel, dim, inputs, ..., max_blocks, block_dim)
                    bd = args[11]
            recorder.note(kernel, bd)
            return result

        def launch_tiled(*args, **kwargs):
            tiled_block_dim.append(kwargs.get("block_dim"))
            try:
                return orig_tiled(*args, **kwargs)  # calls ctx.launch, i.e. the wrapper above
            finally:
                tiled_block_dim.pop()

        ctx.launch, wp.launch = launch, launch
        ctx.launch_tiled, wp.launch_tiled = launch_tiled, launch_tiled

    def uninstall(self) -> None:
        if self._orig is not None:
            import warp as wp
            import warp._src.context as ctx

            ctx.launch, ctx.launch_tiled = self._orig
            wp.launch, wp.launch_tiled = self._orig
            self._orig = None

    def note(self, kernel, block_dim) -> None:
        """Compile ``kernel``'s module for this launch's CUDA block size, if not yet built."""
        bd = int(block_dim) if block_dim is not None and int(block_dim) > 0 else CUDA_DEFAULT_BLOCK_DIM
        module = kernel.module  # a generic kernel's overload for this launch is in it by now
        ident = module.get_module_identifier(bd)
        if ident in self._seen:
            return
        self._seen.add(ident)
        row = self.known.get(ident)
        if row is not None and "error" not in row and os.path.isfile(os.path.join(self.out_dir, ident, row["file"])):
            self.modules.append(row)  # built by an earlier command
        else:
            self.modules.append(compile_module(module, bd, self.out_dir, self.arch))


def compile_module(module, block_dim: int, out_dir: str, arch: int) -> dict:
    """Compile one Warp module variant for ``sm_<arch>`` (cubin) into ``out_dir/<identifier>/``."""
    module.get_module_hash(block_dim)
    ident = module.get_module_identifier(block_dim)
    options = module.resolved_options[block_dim]
    name = module._get_compile_output_name(None, output_arch=arch, use_ptx=False, block_dim=block_dim)
    dest = os.path.join(out_dir, ident)
    row = {"module": module.name, "block_dim": block_dim, "ident": ident, "file": name}
    t0 = time.perf_counter()
    try:
        module._compile(None, dest, name, arch, use_ptx=False, options=options)
        row["files"] = sorted(os.listdir(dest))
    except Exception as e:  # reported and skipped: the GPU compiles this one itself
        row["error"] = f"{type(e).__name__}: {e}"[:500]
    row["seconds"] = round(time.perf_counter() - t0, 2)
    return row


def _pack(src_dir: str, out_dir: str, part_mib: float) -> list[str]:
    """The cubins and metas under ``src_dir`` as a gzipped tar in ``OUT_DIR/warpcache.partNN``."""
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode="w:gz", compresslevel=9) as tar:
        for ident in sorted(os.listdir(src_dir)):
            d = os.path.join(src_dir, ident)
            for f in sorted(os.listdir(d)):
                if f.endswith((".cubin", ".meta")):  # not the generated .cu source
                    tar.add(os.path.join(d, f), arcname=f"{ident}/{f}")
    return write_parts(raw.getvalue(), out_dir, PART, part_mib)


def build(out_dir: str, command: list[str], arch: int = 90, part_mib: float = 8.5) -> dict:
    """Run ``command`` (a Python script and its arguments) recording its launches; write the parts.

    A second build into the same ``out_dir`` (same Warp version and arch) adds to the first: e.g. one
    command per env count, for the modules a solver specialises on the number of worlds."""
    if part_mib <= 0:
        raise SystemExit(f"--part-mib must be positive, got {part_mib}")
    if not command:
        raise SystemExit("no command given: prebuild_cuda_cache.py build OUT_DIR -- SCRIPT.py [ARGS ...]")
    script = command[0]
    if not os.path.isfile(script):
        raise SystemExit(f"command script {script!r} not found (give a Python file, e.g. train/run.py)")
    import warp as wp

    wp.init()
    os.makedirs(out_dir, exist_ok=True)
    earlier = _read_manifest(out_dir)
    if earlier and (earlier.get("warp_version"), earlier.get("arch")) != (wp.__version__, arch):
        earlier = None  # another Warp or arch: start afresh
    work = tempfile.mkdtemp(prefix="warpcache_")  # the cubins while they are built (OUT_DIR keeps only the parts)
    try:
        if earlier:
            load(out_dir, cache_dir=work)  # the earlier build's cubins, which this one adds to
        rec = Recorder(work, arch, known={r["ident"]: r for r in (earlier or {}).get("modules", [])})
        rec.install()
        argv, path0 = sys.argv, sys.path[0]
        sys.argv = list(command)
        sys.path[0] = os.path.dirname(os.path.abspath(script))
        t0 = time.perf_counter()
        status = 0
        try:
            runpy.run_path(script, run_name="__main__")
        except SystemExit as e:
            status = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        finally:
            rec.uninstall()
            sys.argv, sys.path[0] = argv, path0
        if status:
            raise SystemExit(f"the recorded command {' '.join(command)!r} exited with status {status}")
        parts = _pack(work, out_dir, part_mib)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    new = {r["ident"] for r in rec.modules}
    kept = [r for r in (earlier or {}).get("modules", []) if r["ident"] not in new]
    manifest = {
        "warp_version": wp.__version__,
        "arch": arch,
        "commands": (earlier or {}).get("commands", []) + [command],  # a second build adds to the first
        "command_seconds": round(time.perf_counter() - t0, 1),
        "parts": [os.path.basename(p) for p in parts],
        "bytes": sum(os.path.getsize(p) for p in parts),
        "modules": kept + rec.modules,
    }
    with open(os.path.join(out_dir, MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest


def _read_manifest(out_dir: str) -> dict | None:
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def load(parts_dir: str, cache_dir: str | None = None) -> list[str]:
    """Unpack ``warpcache.partNN`` into Warp's kernel cache (``cache_dir`` or ``wp.config.kernel_cache_dir``)."""
    manifest_path = os.path.join(parts_dir, MANIFEST)
    if not os.path.isfile(manifest_path):
        raise SystemExit(f"{MANIFEST} not found in {parts_dir!r}: carry it with the {PART}NN files")
    with open(manifest_path) as f:
        manifest = json.load(f)
    import warp as wp

    if manifest["warp_version"] != wp.__version__:
        raise SystemExit(
            f"the cache was built with Warp {manifest['warp_version']} but this is Warp {wp.__version__}: "
            "its hashes would never match; rebuild it with the same Warp version"
        )
    missing = [p for p in manifest["parts"] if not os.path.isfile(os.path.join(parts_dir, p))]
    if missing:
        raise SystemExit(f"parts missing from {parts_dir!r}: {', '.join(missing)} (carry every {PART}NN)")
    if cache_dir is None:
        wp.init()
        cache_dir = wp.config.kernel_cache_dir
    data = join_parts([os.path.join(parts_dir, p) for p in manifest["parts"]])
    os.makedirs(cache_dir, exist_ok=True)
    names = []
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        for m in tar.getmembers():
            if not m.isfile() or not re.fullmatch(r"wp_[\w.-]+/wp_[\w.-]+\.(cubin|meta)", m.name):
                raise SystemExit(f"unexpected member {m.name!r} in the cache parts: refusing to unpack")
            dest = os.path.join(cache_dir, m.name)
            if os.path.exists(dest):  # Warp's own copy (or an earlier load) wins
                continue
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            tmp = f"{dest}.tmp{os.getpid()}"
            with open(tmp, "wb") as f:
                f.write(tar.extractfile(m).read())
            os.replace(tmp, dest)
            names.append(m.name)
    return names


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    command: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, command = argv[:i], argv[i + 1 :]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="record a command's launches, compile them for sm_ARCH, pack them")
    b.add_argument("out_dir")
    b.add_argument("--arch", type=int, default=90, help="target SM architecture (90: H100 and H200)")
    b.add_argument("--part-mib", type=float, default=8.5, help="size of one part (MiB)")
    ld = sub.add_parser("load", help="unpack the parts into this machine's Warp kernel cache")
    ld.add_argument("parts_dir")
    ld.add_argument("--cache-dir", default=None, help="default: wp.config.kernel_cache_dir")
    args = ap.parse_args(argv)
    if args.cmd == "build":
        m = build(args.out_dir, command, arch=args.arch, part_mib=args.part_mib)
        bad = [r for r in m["modules"] if "error" in r]
        secs = sum(r["seconds"] for r in m["modules"])
        print(
            f"prebuild: {len(m['modules']) - len(bad)} module variants in the cache for sm_{m['arch']} "
            f"(Warp {m['warp_version']}, {secs:.0f} s of compile), {len(bad)} failed; "
            f"{len(m['parts'])} parts, {m['bytes'] / 2**20:.1f} MiB in {args.out_dir}"
        )
        for r in bad:
            print(f"  not built: {r['ident']} (block_dim {r['block_dim']}): {r['error']}")
    else:
        if command:
            raise SystemExit("load takes no command after --")
        names = load(args.parts_dir, args.cache_dir)
        print(f"prebuild: {len(names)} cache files unpacked into Warp's kernel cache")


if __name__ == "__main__":
    main()
