"""``glassmilk ...`` and ``python -m glassmilk ...``: the parser with every subcommand,
`main` (returns the exit status) and `entry` (the console script: exits with it)."""

from __future__ import annotations

import argparse
import sys

from . import __version__, bench, common, fit, presets, render, trace


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="glassmilk",
                                     description="Differentiable renderer and fitter for glass, water, milk and marble.")
    parser.add_argument("--version", action="version", version=f"glassmilk {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (render, trace, bench, fit, presets):
        module.register(sub)
    return parser


def main(argv=None) -> int:
    """Run one command (argv: the arguments after ``glassmilk``; default sys.argv[1:]) and
    return its exit status (see `glassmilk.common.run`)."""
    return common.run(build_parser(), argv)


def entry() -> None:
    """The `glassmilk` console script: `main`, then exit with its status.

    Once JAX has started, the process ends with os._exit after flushing its output,
    skipping the interpreter's teardown of JAX, XLA and the imported modules: 0.4-0.5 s
    of a warm `glassmilk render` that takes 2-3 s (benchmarks/startup.py). Every file a
    command writes is complete by then (written and renamed). After Ctrl-C (status 130)
    this is needed, not only faster: a render may still run on XLA's threads, and a normal
    exit would tear down under them (std::terminate, SIGABRT). A process of a
    distributed run exits normally, so that JAX's runtime shuts down with the others."""
    import os

    rc = main()
    if rc == 130 or _no_teardown_needed():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (BrokenPipeError, OSError, ValueError):  # a closed pipe: status 141 already
                pass
        os._exit(rc)
    sys.exit(rc)


def _no_teardown_needed() -> bool:
    """JAX was imported, and this process is not in a distributed run (whose runtime
    shuts down at exit)."""
    if "jax" not in sys.modules:
        return False  # a fast command (--help, a bad scene): nothing to skip
    try:
        from jax._src import distributed

        return distributed.global_state.client is None and distributed.global_state.service is None
    except Exception:  # another JAX layout: exit normally
        return False


if __name__ == "__main__":
    entry()
