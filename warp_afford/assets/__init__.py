"""Articulated objects: description (``spec``), procedural cabinets, PartNet-Mobility loader, USD I/O
and the shipped train/test sets.

    load_objects(None, "door")                 # shipped door training set (44 objects)
    load_objects("assets_usd/drawer/test")     # a directory of .usda files
    load_objects(["/data/partnet/45146", obj]) # PartNet-Mobility folders, files and objects mixed
    shipped_split("drawer", "test")            # 16 shipped drawer test objects
"""

from __future__ import annotations

import os
from pathlib import Path

from .procedural import BASE_BOX_SLOTS, FAMILIES, PART_BOX_SLOTS, generate, generate_set, pad_boxes, register_family
from .spec import ArticulatedObject, Box, Part, object_digest
from .usd_io import read_object_usd, write_object_usd

USD_SUFFIXES = (".usda", ".usd", ".usdc")
_LAZY = {"SPLITS": "build_shipped", "convex_decompose": "partnet"}

__all__ = [
    "ArticulatedObject",
    "BASE_BOX_SLOTS",
    "Box",
    "FAMILIES",
    "PART_BOX_SLOTS",
    "Part",
    "SPLITS",
    "convex_decompose",
    "generate",
    "generate_set",
    "load_objects",
    "load_partnet",
    "object_digest",
    "pad_boxes",
    "read_object_usd",
    "register_family",
    "shipped_split",
    "write_object_usd",
]


def __getattr__(name):
    # partnet and build_shipped are imported lazily so that `python -m warp_afford.assets.<module>` runs cleanly.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def shipped_split(category: str, split: str) -> list[ArticulatedObject]:
    """The shipped ``split`` ('train' | 'test') of ``category`` ('door' | 'drawer'); see ``build_shipped.shipped_split``."""
    from .build_shipped import shipped_split as _shipped_split

    return _shipped_split(category, split)


def load_partnet(folder, **kwargs) -> list[ArticulatedObject]:
    """See ``partnet.load_partnet``."""
    from .partnet import load_partnet as _load_partnet

    return _load_partnet(folder, **kwargs)


def load_objects(spec=None, category: str | None = None) -> list[ArticulatedObject]:
    """Objects from ``spec``, all of ``category`` ('door', 'drawer', ...) when it is given.

    ``spec``: None (the shipped training split of ``category``); a ``.usda``/``.usd``/``.usdc`` file; a
    ``mobility.urdf`` or PartNet-Mobility folder; a directory searched recursively (sorted) for USD
    files and PartNet-Mobility folders; an ArticulatedObject; or a list of any of these. Raises
    FileNotFoundError for a path that does not exist and ValueError when nothing is found.

    ``category`` selects: which joints of a PartNet-Mobility asset become objects (a cabinet gives
    its doors or its drawers), and which objects a directory search keeps. An object named
    explicitly (a USD file, an ArticulatedObject) of another category is an error naming it, never
    silently dropped.
    """
    if spec is None:
        if category is None:
            raise ValueError("load_objects(None) needs a category ('door' or 'drawer') to pick the shipped set")
        return shipped_split(category, "train")
    items = list(spec) if isinstance(spec, (list, tuple)) else [spec]
    out: list[ArticulatedObject] = []
    for it in items:
        if isinstance(it, ArticulatedObject):
            found = [it]
        elif isinstance(it, (str, os.PathLike)):
            found = _load_path(Path(it), category)
        else:
            raise TypeError(f"load_objects: expected a path or ArticulatedObject, got {type(it).__name__}")
        if category is not None and isinstance(it, (str, os.PathLike)) and Path(it).is_dir():
            found = [o for o in found if o.category == category]  # a search: keep the category's objects
        if category is not None:
            for o in found:
                if o.category != category:
                    where = f" (from {it!s})" if not isinstance(it, ArticulatedObject) else ""
                    raise ValueError(f"load_objects: object {o.name!r}{where} is a {o.category}, not a {category}: "
                                     f"pass only {category} objects")
        out.extend(found)
    if not out:
        raise ValueError(f"load_objects: no {category + ' ' if category else ''}objects found in {spec!s}")
    return out


def _load_path(p: Path, category: str | None) -> list[ArticulatedObject]:
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or directory")
    if p.is_file():
        if p.suffix in USD_SUFFIXES:
            return [read_object_usd(p)]
        if p.name == "mobility.urdf":
            return load_partnet(p.parent, category=category)
        raise ValueError(f"{p}: not an object file (expected .usda/.usd/.usdc or mobility.urdf)")
    if (p / "mobility.urdf").is_file():
        return load_partnet(p, category=category)
    out: list[ArticulatedObject] = []
    found = [False]

    def walk(d: Path):
        for e in sorted(d.iterdir()):
            if e.is_dir():
                if (e / "mobility.urdf").is_file():
                    found[0] = True
                    out.extend(load_partnet(e, category=category))
                else:
                    walk(e)
            elif e.suffix in USD_SUFFIXES:
                found[0] = True
                out.append(read_object_usd(e))

    walk(p)
    if not found[0]:
        raise ValueError(f"{p}: directory contains no .usda/.usd/.usdc files or PartNet-Mobility folders")
    return out
