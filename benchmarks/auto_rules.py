"""The measurements behind `model = "auto"` (render/_auto.py): the error of the dipole
(with J01 single scattering) and of PBD against the random walk (exact transport) on grey
spheres of a few reduced albedos and optical sizes, index-matched, in air and inside a
glass shell, printed as a table.

    python benchmarks/auto_rules.py [--albedos 0.5,0.8,0.95,0.99,0.999] [--sizes 1,3,10,30,100]
                                    [--boundaries matched,air,nested] [--spp 16] [--sss-samples 16]
                                    [--walk-spp 64] [--res 12] [--light directional|sphere] [--quick]
    python benchmarks/auto_rules.py --shell          # the random walk's estimate inside glass
    python benchmarks/auto_rules.py --default-cost   # the examples: their models against auto

The scene: a sphere of radius 1 (mm_per_unit 1), sigma_t' = SIZE (so SIZE is its radius
in transport mean free paths), reduced albedo ALBEDO, g = 0, the same in R, G and B, lit by
one directional light from the upper right front (--light sphere: a sphere light
there, which the random walk's paths find by themselves), black background, seen whole by a RES x
RES camera. "matched": ior 1.0 in air (no boundary); "air": ior 1.3 in air; "nested": ior
1.3 inside a glass sphere (ior 1.5, radius 1.1, lower priority): the medium's boundary
has relative index 1.3/1.5.

Every model renders the image with two keys; the error is the relative difference of the
image means (model / random walk - 1) and its standard error comes from both models'
two-key differences (the per-pixel difference of two keys estimates each pixel's variance
without the image's spatial variation). One process, one device; the times are the
second render's time (the first one compiles where the structure is new): the relative cost of the models.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import render

MODELS = ("dipole", "pbd", "random_walk")
LIGHTS = {
    "directional": {"type": "directional", "direction": [0.5, -0.5, -1.0], "irradiance": 3.0},
    # from the same side, subtending about 20 degrees: the random walk's paths find it by
    # themselves (its next-event estimation covers point and directional lights only)
    "sphere": {"type": "sphere", "center": [3.0, 3.0, 6.0], "radius": 2.5, "radiance": 3.0},
}


def scene_dict(albedo: float, size: float, boundary: str, model: str, res: int, spp: int, sss: int,
               light: str = "directional"):
    sigma_t = float(size)  # radius 1: SIZE transport mean free paths to the centre (g = 0)
    medium = {"type": "translucent", "sigma_a": (1 - albedo) * sigma_t, "sigma_s": albedo * sigma_t, "g": 0.0,
              "ior": 1.0 if boundary == "matched" else 1.3, "model": model}
    shapes = [{"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "material": "m", "priority": 1}]
    materials = {"m": medium}
    if boundary == "nested":
        materials["glass"] = {"type": "dielectric", "ior": 1.5}
        shapes.append({"type": "sphere", "center": [0, 0, 0], "radius": 1.1, "material": "glass", "priority": 0})
    return {
        "camera": {"eye": [0, 0, 6.0], "look_at": [0, 0, 0], "up": [0, 1, 0], "fov": 22, "width": res, "height": res},
        "render": {"spp": spp, "sss_samples": sss, "light_samples": 1, "max_depth": 8},
        "lights": [LIGHTS[light]],
        "materials": materials,
        "shapes": shapes,
    }


def two_renders(d):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the thin-object warning is the point here
        scene = render.scene_from_dict(d, dtype=jnp.float32)
    out, times = [], []
    for k in (1, 2):  # the first render compiles (once per structure): the second one is timed
        t0 = time.perf_counter()
        img = np.asarray(jax.block_until_ready(render.render(scene, jax.random.key(k))), np.float64)
        times.append(time.perf_counter() - t0)
        out.append(img)
    return out[0], out[1], times[1]


def mean_and_var(a, b):
    """The mean of the two-key average image and the variance of that mean."""
    n = a.size
    return float(np.mean(0.5 * (a + b))), float(np.mean((a - b) ** 2) / (4 * n))


def shell_ratios(res: int, walk_spp: int, spp: int, sss: int):
    """The image of a sphere (albedo 0.5, 100 mfp) inside a thin glass shell of a few
    indices, relative to the same sphere in air, for the random walk and the dipole
    (directional light, one key)."""
    print("| shell ior | random walk / in air | dipole / in air | random walk / dipole ratio | n^2 |")
    print("|---|---|---|---|---|")
    ratios = {}
    for model, n in (("random_walk", walk_spp), ("dipole", spp)):
        base = None
        for ior in (None, 1.0, 1.2, 1.5):
            d = scene_dict(0.5, 100, "air" if ior is None else "nested", model, res, n, sss)
            if ior is not None:
                d["materials"]["glass"]["ior"] = ior
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                scene = render.scene_from_dict(d, dtype=jnp.float32)
            m = float(np.mean(np.asarray(render.render(scene, jax.random.key(1)), np.float64)))
            base = base or m
            ratios[model, ior] = m / base
    for ior in (1.0, 1.2, 1.5):
        rw, dp = ratios["random_walk", ior], ratios["dipole", ior]
        print(f"| {ior} | {rw:.3f} | {dp:.3f} | {rw / dp:.2f} | {ior * ior:.2f} |", flush=True)


def default_cost(spp: int, sss: int):
    """Render time of the translucent examples at 1/8 resolution: the files' models
    (dipole) against model = "auto" at the default tolerance (one key after compiling)."""
    print("| scene | auto picks | dipole (s) | auto (s) | auto / dipole |")
    print("|---|---|---|---|---|")
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples", "scenes")
    for name in ("milk_sphere", "marble_scales", "skim_vs_whole", "milk_in_glass_sphere"):
        times = []
        for model in (None, "auto"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                scene = render.load_scene(os.path.join(root, name + ".toml"), spp=spp, sss_samples=sss,
                                          dtype=jnp.float32, sss_model=model)
            scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
            jax.block_until_ready(render.render(scene, jax.random.key(0)))
            t0 = time.perf_counter()
            jax.block_until_ready(render.render(scene, jax.random.key(1)))
            times.append(time.perf_counter() - t0)
        picks = ", ".join(f"{k}={c.model}" for k, c in scene.structure.model_choices().items())
        print(f"| {name} | {picks} | {times[0]:.2f} | {times[1]:.2f} | {times[1] / times[0]:.1f}x |", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--albedos", default="0.5,0.8,0.95,0.99,0.999")
    ap.add_argument("--sizes", default="1,3,10,30,100")
    ap.add_argument("--boundaries", default="matched,air,nested")
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--sss-samples", type=int, default=16)
    ap.add_argument("--walk-spp", type=int, default=64)
    ap.add_argument("--res", type=int, default=12)
    ap.add_argument("--light", choices=tuple(LIGHTS), default="directional")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 8x8, few samples, two cells")
    ap.add_argument("--shell", action="store_true",
                    help="instead: a sphere in a thin glass shell of ior 1.0, 1.2, 1.5 against the sphere in air")
    ap.add_argument("--default-cost", action="store_true",
                    help="instead: the translucent examples' render time, their files' models against auto")
    args = ap.parse_args(argv)
    if args.shell:
        return shell_ratios(args.res, args.walk_spp, args.spp, args.sss_samples)
    if args.default_cost:
        return default_cost(args.spp, args.sss_samples)
    albedos = [float(x) for x in args.albedos.split(",")]
    sizes = [float(x) for x in args.sizes.split(",")]
    bounds = args.boundaries.split(",")
    if args.quick:
        albedos, sizes, bounds, args.res, args.spp, args.sss_samples, args.walk_spp = [0.99], [3.0, 30.0], ["air"], 8, 4, 4, 16
    print(f"{args.light} light, {args.res}x{args.res}, BSSRDFs {args.spp} spp x {args.sss_samples} sss samples, random walk {args.walk_spp} spp, "
          f"two keys each; jax {jax.__version__} on {jax.default_backend()}, {os.cpu_count()} cores")
    print("| boundary | reduced albedo | radius (mfp) | dipole error | PBD error | random walk mean (+- s.e.) "
          "| t dipole (s) | t PBD (s) | t walk (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for b in bounds:
        for a in albedos:
            for s in sizes:
                ref = two_renders(scene_dict(a, s, b, "random_walk", args.res, args.walk_spp, 1, args.light))
                m_ref, v_ref = mean_and_var(ref[0], ref[1])
                cells, times = [], []
                for model in ("dipole", "pbd"):
                    x = two_renders(scene_dict(a, s, b, model, args.res, args.spp, args.sss_samples, args.light))
                    m, v = mean_and_var(x[0], x[1])
                    err = m / m_ref - 1
                    se = (m / m_ref) * math.sqrt(v / m**2 + v_ref / m_ref**2)
                    cells.append(f"{err:+.1%} +- {se:.1%}")
                    times.append(x[2])
                print(f"| {b} | {a:g} | {s:g} | {cells[0]} | {cells[1]} | {m_ref:.4g} (+- {math.sqrt(v_ref) / m_ref:.1%}) "
                      f"| {times[0]:.2f} | {times[1]:.2f} | {ref[2]:.2f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
