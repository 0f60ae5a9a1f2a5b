"""Fits against Mitsuba 3's volumetric references: the dipole and the random walk.

    python benchmarks/fit_random_walk.py [--scenes milk,marble] [--pool 4] [--spp 256]
                                         [--dipole-spp 16*pool^2 --sss-samples 32] [--max-steps 20]
                                         [--resample 1] [--jacobian-keys 2] [--direct] [--quick]

Targets: `tests/data/milk_sphere_volpath_x8.exr` (whole milk) and
`tests/data/marble_scales_volpath_x8.exr` (marble; the middle sphere, 10 mm per unit,
selected by a mask, its material `marble_mid` fitted), each pooled a further
`--pool` x `--pool` (box filter: equal to the scene rendered at 1/(8 pool) resolution).
Both fits start from the skim-milk preset. The ladder `dipole,random_walk:SPP` is run:
the dipole fit (`--dipole-spp` x `--sss-samples`), then the random walk (`--spp` camera
samples per pixel) from the dipole's solution; `--direct` fits the random walk from the
start instead. Printed per scene: the measured coefficients (Jensen et al. 2001, the
presets the references were rendered with; Mitsuba's media are isotropic with
sigma_s' as sigma_s), the dipole's and the random walk's fitted values with standard
errors, ratios to the measured values, z-scores, the acceptance test (sigma_s' within 5 %,
sigma_a within 30 % and 3 standard errors), losses, steps and time per rung.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import ROOT, machine_line, parser  # noqa: E402

CASES = {
    # name: (scene file, reference, fitted material, preset measured, mask of the fitted sphere)
    "milk": ("milk_sphere.toml", "milk_sphere_volpath_x8.exr", "milk", "wholemilk", None),
    "marble": ("marble_scales.toml", "marble_scales_volpath_x8.exr", "marble_mid", "marble", "middle"),
}


def middle_mask(h: int, w: int) -> np.ndarray:
    """Columns of the middle sphere of marble_scales (x in [-1.3, 1.3] scene units at the
    sphere's depth: half-way to the neighbours), every row."""
    import math

    # camera at z = 9, fov 35 (vertical), aspect w / h; half-width of the view at depth 9
    half_h = 9 * math.tan(math.radians(35) / 2)
    half_w = half_h * w / h
    x = (np.arange(w) + 0.5) / w * 2 * half_w - half_w
    return np.broadcast_to(np.abs(x) < 1.3, (h, w)).copy()


def run_case(name, args):
    import jax.numpy as jnp

    import dipole
    import fit
    import render
    from render._image_io import read_image
    from render._metrics import block_average

    scene_file, ref_file, material, measured, mask_kind = CASES[name]
    ref = np.asarray(read_image(os.path.join(ROOT, "tests", "data", ref_file)), np.float64)
    k = args.pool
    if k > 1:
        ref = block_average(ref, k)
    h, w = ref.shape[:2]
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", scene_file), dtype=jnp.float32,
                              spp=args.dipole_spp, sss_samples=args.sss_samples, chunk_size=args.chunk_size)
    scene = scene.with_camera(width=w, height=h)
    mask = middle_mask(h, w) if mask_kind == "middle" else None
    models = [f"random_walk:{args.spp}"] if args.direct else ["dipole", f"random_walk:{args.spp}"]
    t0 = time.perf_counter()

    def on_step(info):
        if args.verbose:
            print(f"    [{name}] {info.line()}", flush=True)

    res = fit.fit_materials(scene, ref.astype(np.float32), material, init="skimmilk", mask=mask, models=models,
                            max_steps=args.max_steps, resample=args.resample, jacobian_keys=args.jacobian_keys,
                            on_step=on_step)
    elapsed = time.perf_counter() - t0
    if args.verbose:
        print(res.summary(), flush=True)
    pre = dipole.presets[measured]
    sa_true = np.asarray(pre.sigma_a, np.float64)
    sp_true = np.asarray(pre.sigma_s * (1 - pre.g), np.float64)
    rows = []
    rungs = res.ladder if res.ladder else (res,)
    for r in rungs:
        m = r.materials[material]
        rows.append((r.model, m, r))
    return dict(name=name, size=f"{w}x{h}", sa_true=sa_true, sp_true=sp_true, rows=rows, time=elapsed)


def accept(m, sa_true, sp_true):
    sp_ok = np.abs(m.sigma_s_prime / sp_true - 1) <= 0.05
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (m.sigma_a - sa_true) / m.sigma_a_err
    sa_ok = (np.abs(m.sigma_a / sa_true - 1) <= 0.30) & (np.abs(z) <= 3)
    return sp_ok, sa_ok, z


def print_case(c):
    sa_true, sp_true = c["sa_true"], c["sp_true"]
    print(f"\n{c['name']} ({c['size']} px; whole fit {c['time']:.0f} s)")
    header = "| 1/mm | measured | " + " | ".join(f"{model} fit" for model, _, _ in c["rows"]) + " |"
    print(header)
    print("|" + "---|" * (2 + len(c["rows"])))
    for key, true in (("sigma_a", sa_true), ("sigma_s_prime", sp_true)):
        for ch, label in enumerate("RGB"):
            cells = []
            for _, m, _ in c["rows"]:
                v, e = getattr(m, key)[ch], getattr(m, key + "_err")[ch]
                z = f"z {(v - true[ch]) / e:+.1f}" if np.isfinite(e) and e > 0 else "undetermined"
                cells.append(f"{v:.4g} +- {e:.2g} (x{v / true[ch]:.2f}, {z})")
            name = "sigma_s'" if key == "sigma_s_prime" else key
            print(f"| {name} {label} | {true[ch]:.4g} | " + " | ".join(cells) + " |")
    cells = [f"loss {r.loss_history[0]:.4g} -> {r.loss_history[-1]:.4g}, RMSE {r.rel_rmse[0]:.4f}, "
             f"{r.num_steps} steps, {r.time_s:.0f} s" for _, _, r in c["rows"]]
    print("| fit | | " + " | ".join(cells) + " |")
    model, m, _ = c["rows"][-1]
    sp_ok, sa_ok, z = accept(m, sa_true, sp_true)
    print(f"acceptance ({model}): sigma_s' within 5 %: {sp_ok.tolist()}; sigma_a within 30 % and 3 SE: "
          f"{sa_ok.tolist()} (z {np.round(z, 2).tolist()}): {'PASS' if sp_ok.all() and sa_ok.all() else 'FAIL'}")


def main():
    p = parser(__doc__)
    p.add_argument("--scenes", default="milk,marble")
    p.add_argument("--pool", type=int, default=4, help="further KxK pooling of the 8x8-block references (default 4)")
    p.add_argument("--spp", type=int, default=256, help="random-walk camera samples per pixel (default 256)")
    p.add_argument("--dipole-spp", type=int, default=None,
                   help="dipole camera samples per pixel (default 16 x pool^2: the samples per area of the "
                        "tests' 24x24 dipole fit)")
    p.add_argument("--sss-samples", type=int, default=32)
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=20)
    p.add_argument("--resample", type=int, default=1)
    p.add_argument("--jacobian-keys", type=int, default=2)
    p.add_argument("--direct", action="store_true", help="fit the random walk from the start (no dipole rung)")
    p.add_argument("-v", "--verbose", action="store_true", help="print every step and the fits' summaries")
    args = p.parse_args()
    if args.quick:
        args.pool, args.spp, args.max_steps, args.resample, args.jacobian_keys = 4, 16, 3, 0, 1
    if args.dipole_spp is None:
        args.dipole_spp = 16 * args.pool ** 2
    print(machine_line())
    print(f"pool {args.pool}, random walk {args.spp} spp, dipole {args.dipole_spp} spp x {args.sss_samples} sss, "
          f"max {args.max_steps} steps, {args.resample} re-freezing rounds, {args.jacobian_keys} Jacobian keys, "
          f"{'random walk from the start' if args.direct else 'ladder dipole -> random walk'}", flush=True)
    for name in [s.strip() for s in args.scenes.split(",")]:
        print_case(run_case(name, args))
        sys.stdout.flush()


if __name__ == "__main__":
    main()
