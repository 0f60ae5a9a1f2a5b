"""Jensen et al. 2001's measurement: a narrow collimated beam at normal incidence on a flat
slab of the material (a half-space), photographed from straight above, the radial fall-off
of the image fitted for sigma_a and sigma_s' per RGB channel (glassmilk's `fit`,
Levenberg-Marquardt), for marble and for skim milk.

The scene is examples/scenes/beam_slab.toml (a directional light with `beam_origin` and
`beam_radius`: 0.5 mm, smaller than a pixel). The image is two strips of the photograph from the beam's centre
outwards (W x 4 px each): one at `--pixel` mm per pixel, long enough for about five
diffusion lengths of the reddest channel, and one 5x magnified, which resolves the first
few mean free paths around the beam (where sigma_s' shows apart from sigma_a). The fall-off spans many decades, so the strip is cut
into bands of columns (rings about the beam) and each band is a target of its own (the
same image, a mask per band; the columns that hold the beam's footprint are left out:
the fall-off outside the beam is fitted): the fit's residuals are relative to each band's mean, and
the far bands, which carry the diffusion length, weigh as much as the bright centre.

The target is rendered by the **dipole** (the model the fit uses: the test is of what the
set-up determines, not of the dipole's accuracy) at 4x the fit's samples per pixel
(four renders with other keys, averaged), plus Gaussian camera noise of `--noise` (2 %) of each pixel's value
(a bracketed high-dynamic-range photograph: about constant relative noise). The fit
starts from every coefficient off by x2 (sigma_a) and x0.5 (sigma_s).

    python examples/fit_beam.py            # marble and skim milk, 96x4 px, fit 16 spp x 16 probe points
    python examples/fit_beam.py --quick    # marble only, 16x2 px, 1 spp x 4, 3 steps (the test suite)
"""

from __future__ import annotations

import os
import time

import numpy as np

from _example_common import SCENES, parser, script_main

# per material: the preset and the strip's pixel size (mm): 96 px span about five diffusion
# lengths of red (8.5 mm in marble, 18 mm in skim milk)
MATERIALS = {"marble": ("marble", 0.5), "skimmilk": ("skimmilk", 1.0)}


def strip_scene(preset: str, pixel_mm: float, width: int, height: int, settings: dict):
    """beam_slab.toml with `preset` and a camera whose image is the strip x in [-pixel, (W-1) pixel],
    |z| <= height pixel / 2 (pixel c covers [(c - 1) pixel, c pixel])."""
    import jax.numpy as jnp

    import render

    scene = render.load_scene(os.path.join(SCENES, "beam_slab.toml"), dtype=jnp.float32, **settings)
    cam_h = float(scene.camera.eye[1])
    fov = 2 * np.degrees(np.arctan(height * pixel_mm / 2 / cam_h))
    xc = (width / 2 - 1) * pixel_mm
    scene = scene.with_camera(width=width, height=height, fov=jnp.float32(fov),
                              eye=jnp.asarray([xc, cam_h, 0.0], jnp.float32),
                              look_at=jnp.asarray([xc, 0.0, 0.0], jnp.float32))
    import dipole

    pre = dipole.preset(preset)
    return scene.with_material("slab", sigma_a=np.asarray(pre.sigma_a, np.float64),
                               sigma_s=np.asarray(pre.sigma_s, np.float64), ior=float(pre.eta))


def band_masks(width: int, height: int, bands: int, skip: int) -> list[np.ndarray]:
    """`bands` masks of consecutive columns from column `skip` on (equal widths)."""
    edges = np.linspace(skip, width, bands + 1).round().astype(int)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        m = np.zeros((height, width), bool)
        m[:, a:b] = True
        out.append(m)
    return out


def outside_beam(radius: float, pixel: float) -> int:
    """The first column wholly outside the beam: pixel c covers x in [(c - 1) pixel, c pixel]."""
    return int(np.ceil(radius / pixel - 1e-9)) + 1


def fit_one(name: str, args, rng) -> dict:
    import jax

    import fit
    import render

    preset, pixel = MATERIALS[name]
    if args.pixel is not None:
        pixel = args.pixel
    if args.quick:
        width, height, bands, settings, steps = 16, 2, 2, dict(spp=1, sss_samples=4, light_samples=1), 3
        pixel *= 6
    else:
        width, height, bands, settings, steps = args.width, 4, args.bands, dict(spp=args.spp, sss_samples=16,
                                                                                 light_samples=1), args.max_steps
    # two strips of the same photograph: the whole fall-off, and the first pixels around
    # the beam magnified 5x (the same image size: one compiled render for both)
    views = [(pixel, bands), (pixel / 5, max(2, bands // 2))][:args.strips]
    scenes = [strip_scene(preset, px, width, height, settings) for px, _ in views]
    true = scenes[0].material_params("slab")
    sa_true, ss_true = np.asarray(true["sigma_a"], np.float64), np.asarray(true["sigma_s"], np.float64)
    radius = float(scenes[0].directional_lights.beam_radius[0])
    per_scene, targets, masks = [], [], []
    for scene, (px, nb) in zip(scenes, views):
        # the target: 4x the samples with other keys (four renders averaged: the same
        # compiled program), then the camera's relative noise
        seed = scene.settings.seed
        clean = np.mean([np.asarray(render.render(scene, jax.random.key(seed + 1 + i)), np.float64) for i in range(4)],
                        axis=0)
        target = clean * (1 + args.noise * rng.standard_normal(clean.shape))
        for m in band_masks(width, height, nb, outside_beam(radius, px)):
            per_scene.append(scene)
            targets.append(target)
            masks.append(m)
    scene = scenes[0]
    init = {"slab": {"sigma_a": 2 * sa_true, "sigma_s": 0.5 * ss_true}}
    print(f"fit_beam {name}: {len(views)} strip(s) of {width}x{height} px, {' and '.join(f'{v[0]:g}' for v in views)} "
          f"mm per pixel, beam radius "
          f"{radius:g} mm, fit spp {scene.settings.spp} x "
          f"{scene.settings.sss_samples} probe points, target 4x spp (4 other keys) and {100 * args.noise:g} % "
          f"noise, {len(targets)} bands, start: sigma_a x2, sigma_s x0.5", flush=True)
    t0 = time.perf_counter()
    res = fit.fit_materials(per_scene, targets, "slab", mask=masks, init=init, max_steps=steps,
                            resample=0 if args.quick else 2, jacobian_keys=2 if args.quick else 4,
                            key=jax.random.key(scene.settings.seed))
    seconds = time.perf_counter() - t0
    m = res.materials["slab"]
    print(res.summary())
    rows = []
    print(f"{'':10}{'channel':>8}{'true':>12}{'fitted':>12}{'+-':>10}{'error':>9}{'z':>7}")
    for key, val, err, tru in (("sigma_a", m.sigma_a, m.sigma_a_err, sa_true),
                               ("sigma_s'", m.sigma_s_prime, m.sigma_s_prime_err, ss_true)):
        for c, ch in enumerate("RGB"):
            e = val[c] / tru[c] - 1
            z = (val[c] - tru[c]) / err[c]
            rows.append((key, ch, tru[c], val[c], err[c], e, z))
            print(f"{key:10}{ch:>8}{tru[c]:12.5g}{val[c]:12.5g}{err[c]:10.2g}{100 * e:8.2f}%{z:7.2f}")
    worst = max(abs(r[5]) for r in rows)
    print(f"fit_beam {name}: largest error {100 * worst:.1f} %, largest |z| {max(abs(r[6]) for r in rows):.2f}; "
          f"fit {seconds:.0f} s", flush=True)
    os.makedirs(args.out, exist_ok=True)
    png = os.path.join(args.out, f"fit_beam_{name}.png")
    fit.side_by_side(png, res)
    return {"result": res, "rows": rows, "worst": worst, "png": png, "seconds": seconds,
            "true": (sa_true, ss_true)}


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--materials", default=None, help="comma-separated: marble,skimmilk (default both; marble with --quick)")
    p.add_argument("--noise", type=float, default=0.02, help="the target's relative camera noise per pixel (default 0.02)")
    p.add_argument("--width", type=int, default=96, help="strip length in pixels (default 96)")
    p.add_argument("--pixel", type=float, help="mm per pixel (default: 0.5 for marble, 1 for skim milk)")
    p.add_argument("--bands", type=int, default=8, help="rings (bands of columns) fitted as separate targets (default 8)")
    p.add_argument("--max-steps", type=int, default=30)
    p.add_argument("--strips", type=int, choices=(1, 2), default=2,
                   help="1: the fall-off strip alone; 2 (default): also the strip magnified 5x around the beam")
    args = p.parse_args(argv)
    if args.spp is None:
        args.spp = 16
    names = (args.materials or ("marble" if args.quick else "marble,skimmilk")).split(",")
    for n in names:
        if n not in MATERIALS:
            raise SystemExit(f"fit_beam: unknown material {n!r}; expected one of {', '.join(MATERIALS)}")
    rng = np.random.default_rng(1 if args.seed is None else args.seed)
    t0 = time.perf_counter()
    out = {n: fit_one(n, args, rng) for n in names}
    print(f"fit_beam: done in {time.perf_counter() - t0:.1f} s (compile included)", flush=True)
    return out


if __name__ == "__main__":
    script_main(main)
