"""One-line errors for the ``train/`` commands.

A bad input (unknown task or variant, missing file, malformed asset, no GPU where one is asked for)
raises ``ValueError``, ``FileNotFoundError`` or :class:`NoGPUError` with a message that names the bad
value and what to do. The commands print that message as one line instead of a traceback;
``WARP_AFFORD_TRACEBACK=1`` shows the traceback (for bug reports). A ``ValueError`` raised inside a
library (numpy, torch, Warp, Newton) rather than by the project's own checks is a bug, not an input
error: it keeps its traceback. Its subclasses stay one line wherever they are raised: they name a
malformed input (``json.JSONDecodeError``, ``UnicodeDecodeError`` of a bad file).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

_ROOT = os.path.dirname(os.path.dirname(os.path.realpath(__file__)))
_PROJECT_DIRS = tuple(os.path.join(_ROOT, d) for d in ("warp_afford", "kernels", "train"))
"""Where the project's own code lies (``kernels/`` is mapped into the package as ``warp_afford.kernels``)."""


def refuse_owned(overrides, owned: dict | None) -> None:
    """A ``ValueError`` ``"--set KEY: <owned[KEY]>"`` for the first key of ``overrides`` that a
    command sets by other means (``owned``: key -> what to do instead, e.g. ``"use --cloud-mode"``)."""
    for key in overrides:
        if owned and key in owned:
            raise ValueError(f"--set {key}: {owned[key]}")


def parse_set(items, owned: dict | None = None) -> dict:
    """``--set`` items ``["a__b=1", "c=fixed"]`` -> ``{"a__b": 1, "c": "fixed"}``: values as Python
    literals where they parse as one, else strings. A malformed item, or a key of ``owned``
    (:func:`refuse_owned`), is a ``ValueError`` naming it; a key given twice keeps its last value."""
    import ast

    out = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. --set success_fraction=0.75 or --set scene__nconmax=64")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    refuse_owned(out, owned)
    return out


def set_items(overrides: dict) -> list[str]:
    """``--set`` overrides as sorted canonical ``KEY=VALUE`` items (strings quoted), which
    :func:`parse_set` reads back to the same dict (how a run records them in its run_info)."""
    return [f"{k}={overrides[k]!r}" if isinstance(overrides[k], str) else f"{k}={overrides[k]}" for k in sorted(overrides)]


def format_set(overrides: dict) -> str:
    """The canonical one-cell form of ``--set`` overrides (sorted ``key=value`` joined by ``;``; '' for none)."""
    return ";".join(set_items(overrides))


class NoGPUError(RuntimeError):
    """A CUDA device was asked for on a machine without one."""


USER_ERRORS = (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, NoGPUError)
"""Exceptions that carry an input error's message (printed as one line by :func:`run_cli`)."""


def raised_by_project(exc: BaseException) -> bool:
    """Whether the innermost Python frame of ``exc``'s traceback is the project's own code
    (warp_afford/, kernels/, train/; an error raised in C code counts for the Python frame that called it)."""
    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    path = os.path.realpath(tb.tb_frame.f_code.co_filename)
    return any(os.path.commonpath([path, d]) == d for d in _PROJECT_DIRS)


def run_cli(main: Callable[[], object]) -> None:
    """Run a command's ``main()``; an input error (:data:`USER_ERRORS`) becomes one line on stderr
    and exit status 2. A plain ``ValueError`` from inside a library keeps its traceback (a bug)."""
    try:
        main()
    except USER_ERRORS as exc:
        if os.environ.get("WARP_AFFORD_TRACEBACK", "") not in ("", "0"):
            raise
        if type(exc) is ValueError and not raised_by_project(exc):
            raise
        prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "warp-afford"
        msg = str(exc) if not isinstance(exc, OSError) or not exc.filename else f"{exc.strerror}: {exc.filename}"
        print(f"{prog}: error: {msg}  [WARP_AFFORD_TRACEBACK=1 shows where]", file=sys.stderr)
        sys.exit(2)
