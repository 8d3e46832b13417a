"""One-line errors for the ``train/`` commands.

A bad input (unknown task or variant, missing file, malformed asset, no GPU where one is asked for)
raises ``ValueError``, ``FileNotFoundError`` or :class:`NoGPUError` with a message that names the bad
value and what to do. The commands print that message as one line instead of a traceback;
``WARP_AFFORD_TRACEBACK=1`` shows the traceback (for bug reports).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable


class NoGPUError(RuntimeError):
    """A CUDA device was asked for on a machine without one."""


USER_ERRORS = (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, NoGPUError)
"""Exceptions that carry an input error's message (printed as one line by :func:`run_cli`)."""


def run_cli(main: Callable[[], object]) -> None:
    """Run a command's ``main()``; an input error (:data:`USER_ERRORS`) becomes one line on stderr
    and exit status 2."""
    try:
        main()
    except USER_ERRORS as exc:
        if os.environ.get("WARP_AFFORD_TRACEBACK", "") not in ("", "0"):
            raise
        prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "warp-afford"
        msg = str(exc) if not isinstance(exc, OSError) or not exc.filename else f"{exc.strerror}: {exc.filename}"
        print(f"{prog}: error: {msg}  [WARP_AFFORD_TRACEBACK=1 shows where]", file=sys.stderr)
        sys.exit(2)
