"""The shipped object set (``assets_usd/``), built by one command:

    python -m warp_afford.assets.build_shipped            # (re)write assets_usd/ next to the package
    python -m warp_afford.assets.build_shipped --check    # verify the committed files are up to date
    python -m warp_afford.assets.build_shipped --out DIR  # write elsewhere

Layout: ``<category>/<split>/<name>.usda`` (door: 44 train / 12 test, drawer: 44 / 16, the paper's
split sizes) and ``manifest.json`` (per split, in order: name, file, family, variant, seed,
overrides, sha256). Each split is ``procedural.generate_set(category, count, seed)`` with the fixed
seeds in ``SPLITS``, so train and test objects never share a seed. The output is bit-identical on
every run (deterministic generator, shortest round-trip float text, no timestamps).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from .procedural import SET_MIX, generate_set
from .spec import ArticulatedObject

SPLITS: dict[str, dict[str, tuple[int, int]]] = {
    "door": {"train": (44, 1), "test": (12, 2)},
    "drawer": {"train": (44, 3), "test": (16, 4)},
}
"""category -> split -> (object count, ``generate_set`` seed)."""
MANIFEST_VERSION = 1
COMMAND = "python -m warp_afford.assets.build_shipped"


def default_dir() -> Path:
    """``assets_usd/`` next to the ``warp_afford`` package directory (the repository root)."""
    return Path(__file__).resolve().parent.parent.parent / "assets_usd"


def _check_split(category: str, split: str):
    if category not in SPLITS:
        raise ValueError(f"Unknown category {category!r}; shipped categories: {sorted(SPLITS)}")
    if split not in SPLITS[category]:
        raise ValueError(f"Unknown split {split!r} for {category!r}; splits: {sorted(SPLITS[category])}")


def shipped_objects(category: str, split: str) -> list[ArticulatedObject]:
    """The shipped split generated in memory (identical to the objects stored in ``assets_usd/``)."""
    _check_split(category, split)
    count, seed = SPLITS[category][split]
    return generate_set(category, count, seed)


def shipped_split(category: str, split: str) -> list[ArticulatedObject]:
    """The shipped ``split`` ('train' or 'test') of ``category`` ('door' or 'drawer'), in manifest order.

    Read from ``assets_usd/`` next to the package when it is there (``manifest.json`` present);
    otherwise generated in memory from the same seeds: the objects are identical either way.
    """
    from .usd_io import read_object_usd

    _check_split(category, split)
    d = default_dir()
    mf = d / "manifest.json"
    if not mf.is_file():
        return shipped_objects(category, split)
    try:
        entries = json.loads(mf.read_text())["splits"][category][split]
    except (json.JSONDecodeError, KeyError) as e:
        raise ValueError(f"{mf}: malformed manifest ({type(e).__name__}: {e})") from None
    return [read_object_usd(d / e["file"]) for e in entries]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build(out_dir=None) -> dict:
    """Write every split and ``manifest.json`` under ``out_dir`` (default ``default_dir()``); removes
    stale ``.usda`` files of the split folders; returns the manifest."""
    from .usd_io import write_object_usd

    out = Path(out_dir) if out_dir is not None else default_dir()
    manifest = {"version": MANIFEST_VERSION, "command": COMMAND, "splits": {}}
    for category, splits in SPLITS.items():
        manifest["splits"][category] = {}
        mix = SET_MIX[category]
        for split in splits:
            d = out / category / split
            d.mkdir(parents=True, exist_ok=True)
            entries, keep = [], set()
            for i, obj in enumerate(shipped_objects(category, split)):
                p = write_object_usd(obj, d / f"{obj.name}.usda")
                keep.add(p.name)
                entries.append(
                    {
                        "name": obj.name,
                        "file": f"{category}/{split}/{p.name}",
                        "family": obj.extra["family"],
                        "overrides": mix[i % len(mix)][1],
                        "variant": obj.variant,
                        "seed": obj.seed,
                        "sha256": _sha256(p),
                    }
                )
            for stale in d.glob("*.usda"):
                if stale.name not in keep:
                    stale.unlink()
            manifest["splits"][category][split] = entries
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return manifest


def check(out_dir=None) -> list[str]:
    """Problems of the files under ``out_dir`` against a fresh in-memory build ([] = up to date)."""
    import tempfile

    out = Path(out_dir) if out_dir is not None else default_dir()
    with tempfile.TemporaryDirectory() as tmp:
        fresh = build(tmp)
        problems = []
        if not (out / "manifest.json").is_file() or (out / "manifest.json").read_bytes() != (Path(tmp) / "manifest.json").read_bytes():
            problems.append(f"{out / 'manifest.json'}: differs from a fresh build")
        for splits in fresh["splits"].values():
            for entries in splits.values():
                for e in entries:
                    p = out / e["file"]
                    if not p.is_file():
                        problems.append(f"{p}: missing")
                    elif _sha256(p) != e["sha256"]:
                        problems.append(f"{p}: sha256 differs from a fresh build")
    return problems


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description="Build the shipped procedural object set (assets_usd/)")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: assets_usd/ in the repository)")
    ap.add_argument("--check", action="store_true", help="only verify that the files match a fresh build")
    a = ap.parse_args(argv)
    if a.check:
        problems = check(a.out)
        for p in problems:
            print(p)
        print("up to date" if not problems else f"{len(problems)} problem(s)")
        raise SystemExit(1 if problems else 0)
    m = build(a.out)
    n = sum(len(e) for s in m["splits"].values() for e in s.values())
    print(f"wrote {n} objects and manifest.json to {a.out or default_dir()}")


if __name__ == "__main__":
    main()
