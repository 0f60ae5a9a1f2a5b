"""`glassmilk bench SCENE`: compile once, render K times, report compile seconds, the
median render seconds, camera samples (and ray queries) per second and peak memory.
The logic lives in `render._bench`, which the scripts under benchmarks/ use too."""

from __future__ import annotations

import json
import sys


def _resolution(text: str) -> tuple[int, int]:
    import argparse

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 64x48), got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"width and height must be >= 1, got {text!r}")
    return w, h


def register(sub, add_overrides) -> None:
    p = sub.add_parser(
        "bench", help="time a render: compile seconds, median render seconds, samples/s, peak memory",
        description="Compile the render of a TOML scene once (ahead of time, so compile time is measured by "
                    "itself), render it --repeat times, and print compile seconds, the median render seconds, "
                    "camera samples per second (width*height*spp / median), ray queries per second and peak "
                    "memory (peak RSS of this process, XLA's buffer sizes, and JAX's device memory statistics "
                    "where the backend keeps them).")
    p.add_argument("scene", help="scene file (TOML, see docs/scenes.md)")
    p.add_argument("--repeat", type=int, default=5, help="timed renders after compilation (default 5)")
    p.add_argument("--resolution", type=_resolution, metavar="WxH", help="override the camera's width and height")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    add_overrides(p)
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from . import _bench
    from ._cli import UsageError, _load, _setup_jax

    if args.repeat < 1:
        raise UsageError(f"--repeat must be >= 1, got {args.repeat}")
    _setup_jax(args)
    scene = _load(args)
    if args.resolution is not None:
        scene = scene.with_camera(width=args.resolution[0], height=args.resolution[1])
    if not args.json:
        print(f"{args.scene}: compiling ...", file=sys.stderr)
    kwargs = {}
    if getattr(args, "devices", None):
        kwargs["devices"] = args.devices
    result = _bench.bench(scene, repeat=args.repeat, **kwargs)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(_bench.format_result(result))
    return 0
