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
    """The `glassmilk` console script: `main`, then exit with its status. After Ctrl-C
    (status 130) a render may still be running on XLA's threads; a normal interpreter
    exit would then tear down under them (std::terminate, SIGABRT), so the process ends
    at once with os._exit after flushing its output."""
    import os

    rc = main()
    if rc == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
