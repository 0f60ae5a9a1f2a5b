"""The `glassmilk` console script: render's subcommands plus `fit`."""

from __future__ import annotations

import sys

from render._cli import build_parser, run


def main(argv=None) -> int:
    parser, sub = build_parser()
    # the fit subcommand registers here
    return run(parser, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
