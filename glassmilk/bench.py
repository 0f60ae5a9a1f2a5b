"""`glassmilk bench SCENE`: compile once, render K times, report compile seconds, the
median render seconds, camera samples (and ray queries) per second and peak memory.
The logic lives in `render.bench` (render/_bench.py), which the scripts under
benchmarks/ use too. JAX's compilation cache is off here: bench measures compilation."""

from __future__ import annotations

import json
import sys

from . import common
from .common import UsageError


def register(sub) -> None:
    p = sub.add_parser(
        "bench", help="time a render: compile seconds, median render seconds, samples/s, peak memory",
        description="Compile the render of a TOML scene once (ahead of time, so compile time is measured by "
                    "itself, and never from the compilation cache), render it --repeat times, and print compile "
                    "seconds, the median render seconds, camera samples per second (width*height*spp / median), "
                    "ray queries per second and peak memory (peak RSS of this process, XLA's buffer sizes, and "
                    "JAX's device memory statistics where the backend keeps them).")
    p.add_argument("scene", help="scene file (TOML, see docs/scenes.md)")
    p.add_argument("--repeat", type=int, default=5, help="timed renders after compilation (default 5)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    common.add_overrides(p)
    p.set_defaults(func=cmd_bench, use_cache=False)


def cmd_bench(args) -> int:
    common.check_flags(args)
    if args.repeat < 1:
        raise UsageError(f"--repeat must be >= 1, got {args.repeat}")
    checked = common.check_scene(args)
    from render import check_path_ids

    check_path_ids(checked.width, checked.height, checked.settings.spp)
    common.setup_jax(args)
    from render import bench, format_result

    scene = common.load(args)
    if not args.json:
        print(f"{args.scene}: compiling ...", file=sys.stderr)
    result = bench(scene, repeat=args.repeat, devices=args.devices)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(format_result(result))
    return 0
