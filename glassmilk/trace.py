"""`glassmilk trace SCENE --pixel X Y`: print (and plot) the ray tree of one camera ray."""

from __future__ import annotations

import argparse
import math
import sys

from . import common
from .common import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "trace", help="print the ray tree of one camera ray (debug cracks, flipped normals, TIR)",
        description="Follow the camera ray through pixel (X, Y) (X column, Y row, (0, 0) top-left) with the "
                    "renderer's own surface interactions, both branches at every Fresnel choice up to max_depth, "
                    "and print every segment: from, to, shape (index in the scene file, type, material), the "
                    "interface indices n1 -> n2 (or pass-through / opaque), Fresnel R and T, TIR, the branch "
                    "weight and the cumulative throughput.")
    p.add_argument("scene", help="scene file (TOML, see docs/scenes.md)")
    p.add_argument("--pixel", nargs=2, type=int, required=True, metavar=("X", "Y"), help="pixel column and row")
    p.add_argument("--sample", type=int, default=None,
                   help="trace the renderer's camera sample S of that pixel (same jitter as the render with "
                        "the same seed and spp); default: the pixel centre")
    p.add_argument("--threshold", type=float, default=1e-3,
                   help="prune branches whose throughput (max over RGB) is below this (default 1e-3)")
    p.add_argument("--plot", metavar="OUT.png", help="draw the tree over a section of the scene (matplotlib)")
    common.add_overrides(p)
    p.set_defaults(func=cmd_trace)


def cmd_trace(args) -> int:
    common.check_flags(args)
    if not (math.isfinite(args.threshold) and args.threshold >= 0):
        raise UsageError(f"--threshold must be a finite number >= 0, got {args.threshold}")
    if args.plot:
        common.check_output(args.plot, exts=(".png",), what="plot")
    checked = common.check_scene(args)
    common.setup_jax(args)
    from render import camera_sample_ray, format_tree, plot_tree, trace_ray

    scene = common.load(args)
    x, y = args.pixel
    try:
        o, d = camera_sample_ray(scene, x, y, args.sample)
    except ValueError as e:
        raise UsageError(str(e)) from None
    segs = trace_ray(scene, o, d, threshold=args.threshold)
    where = "centre" if args.sample is None else f"sample {args.sample}"
    print(f"{args.scene}: pixel ({x}, {y}) {where}, max_depth {scene.settings.max_depth}, "
          f"threshold {args.threshold:g}: {len(segs)} segments")
    common.print_model_choices(checked.models, sys.stdout)  # model = "auto": which model, and why
    print(format_tree(segs, scene))
    if args.plot:
        if not common.have_matplotlib():
            raise UsageError(f"--plot {args.plot}: {common.NO_MATPLOTLIB}; the tree is printed above")
        plot_tree(scene, segs, args.plot, title=f"{args.scene}: pixel ({x}, {y}) {where}")
        print(f"wrote {args.plot}")
    return 0
