"""The README's commands parse: every ``python train/<script>.py ...`` line of its Commands block for the
scripts with a parser factory is parsed by that parser (a renamed or dropped flag fails here), and a
``two_stage`` line names the task of the ``rl`` run it starts from (session 42 found it did not)."""

from __future__ import annotations

import functools
import importlib.util
import os
import re
import shlex

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PARSERS = {"run": "build_parser", "eval": "build_parser", "probe_kl": "build_parser",
           "bench_overlap": "build_parser", "export_usd": "parse_args"}


def _commands() -> list[tuple[int, str, list[str]]]:
    """``(line number, script, argv)`` of the README lines that run one of :data:`PARSERS`' scripts."""
    out = []
    for n, line in enumerate(open(os.path.join(ROOT, "README.md")), 1):
        m = re.match(r"^(?:python|torchrun [^ ]+) train/(\w+)\.py(.*)$", line.rstrip("\n"))
        if m and m.group(1) in PARSERS:
            argv = shlex.split(m.group(2).split(" #")[0])
            out.append((n, m.group(1), argv))
    return out


@functools.lru_cache(maxsize=None)
def _module(script: str):
    """``train/<script>.py`` imported once (its ``main`` is not run)."""
    spec = importlib.util.spec_from_file_location(f"readme_{script}", os.path.join(ROOT, "train", f"{script}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_lists_commands_of_every_parsed_script():
    assert {s for _, s, _ in _commands()} == set(PARSERS)


@pytest.mark.parametrize("n, script, argv", _commands(), ids=lambda v: str(v) if isinstance(v, int) else None)
def test_readme_command_parses(n, script, argv):
    factory = getattr(_module(script), PARSERS[script])
    try:
        args = factory().parse_args(argv) if PARSERS[script] == "build_parser" else factory(argv)
    except SystemExit as e:  # argparse's exit on an unknown flag or a bad value
        pytest.fail(f"README.md line {n}: `{script}.py {' '.join(argv)}` does not parse ({e})")
    if script == "run" and getattr(args, "pretrained", None):
        run_name = os.path.basename(os.path.dirname(args.pretrained))
        assert run_name.startswith(f"{args.task}_rl_"), (
            f"README.md line {n}: two_stage starts from {args.pretrained} but trains --task {args.task}")
