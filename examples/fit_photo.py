"""Fit skim milk to a photograph-like image: unknown exposure, a colour cast, a coloured
backdrop to mask, sRGB 8-bit JPEG (and, with --lamp, a lamp brighter than the file says).

The scene is the milk sphere of examples/scenes/milk_sphere.toml (a sky and one round
lamp) in front of a diffuse backdrop. The "photograph" is rendered with skim milk at 4x
the fit's samples per pixel and another seed (noise independent of the fit's), with a
checkered blue and orange backdrop the fit's scene does not know (its backdrop is plain
grey), a warm white balance (gains R, G, B = 1.25, 1, 0.75), an exposure that puts the
brightest pixel at 0.9, then sRGB-encoded, quantised to 8 bits and JPEG-compressed
(quality 90, OpenImageIO). The fit reads that JPEG (decoded from sRGB by
colour-science), masks the backdrop (a mask PNG: the pixels the milk and the floor
cover wholly in the fit's scene, `fit.object_coverage`, eroded by one pixel), and fits
sigma_a, sigma_s per channel from whole milk with the exposure and the R and B gains
free (green held: the exposure carries the level).

The sphere stands on a grey card of known albedo (0.5), in the photograph and in the
fit's scene, and the card is inside the mask: it calibrates exposure x gain per channel
(and, with --lamp, the lamp against the sky by the sphere's shadow), as a grey card in
the frame does for a real measurement. Without it the exposure and the gains absorb the
milk's absolute albedo: the fit then drifts to sigma_a -> 0 (albedo 1) at a lower
exposure, with an image as good as the truth's (docs/fitting.md).

With --lamp [SCALE] the photograph's lamp is SCALE (1.4) x as bright and its scale
relative to the sky is fitted too.

Prints recovered against true coefficients and nuisances with standard errors; writes
fit_photo_target.jpg, fit_photo_mask.png, fit_photo_scene.toml (the fit's scene),
fit_photo.png (target | fit | difference), fit_photo_loss.png, fit_photo.exr and
fit_photo.toml into --out. The same fit from the command line:

    glassmilk fit OUT/fit_photo_scene.toml --target OUT/fit_photo_target.jpg --material milk \\
        --mask OUT/fit_photo_mask.png --fit-exposure --fit-white-balance \\
        --init wholemilk -o fitted.toml    # (with --lamp: and --fit-light-scale)

    python examples/fit_photo.py            # 32x32 px, fit 16 spp x 32 BSSRDF samples, target 64 spp
    python examples/fit_photo.py --quick    # 12x12 px, 2 spp, 4 samples, 3 steps
    python examples/fit_photo.py --lamp     # the lamp 1.4x as bright, its scale fitted too
"""

from __future__ import annotations

import os
import time

import numpy as np

from _example_common import SCENES, fit_settings, parser, report_fit, script_main

MATERIAL = "milk"
GAINS = np.array([1.25, 1.0, 0.75])  # the camera's white balance (a warm cast)
LAMP = 1.4  # with --lamp: the lamp's radiance relative to the scene file's (the sky's is the file's)
JPEG_QUALITY = 90
BACKDROP = dict(albedo=[0.15, 0.3, 0.7], checker_albedo=[0.8, 0.45, 0.1])  # the photograph's, unknown to the fit


def scene_text(width: int, height: int, settings: dict) -> str:
    """milk_sphere.toml at width x height with the fit's settings, a grey backdrop and a
    grey card (albedo 0.5) as the floor the sphere stands on."""
    with open(os.path.join(SCENES, "milk_sphere.toml")) as f:
        text = f.read()
    head, _, rest = text.partition("[render]")
    head = head.replace("width = 192", f"width = {width}").replace("height = 192", f"height = {height}")
    rest = rest.split("\n\n", 1)[1]  # drop the file's [render] table
    render_table = "[render]\n" + "".join(f"{k} = {v}\n" for k, v in settings.items())
    backdrop = ('\n[materials.backdrop]\ntype = "diffuse"\nalbedo = 0.5\n'
                "checker = { albedo = 0.5, size = 8.0 }\n\n"
                '[materials.card]\ntype = "diffuse"\nalbedo = 0.5\n\n'
                '[[shapes]]\ntype = "plane"\npoint = [0.0, 0.0, -25.0]\nnormal = [0.0, 0.0, 1.0]\nmaterial = "backdrop"\n\n'
                '[[shapes]]\ntype = "plane"\npoint = [0.0, -10.001, 0.0]\nnormal = [0.0, 1.0, 0.0]\nmaterial = "card"\n')
    return head + render_table + "\n" + rest + backdrop


def write_jpeg(path: str, linear: np.ndarray, quality: int) -> None:
    """8-bit sRGB (colour-science's encoding), JPEG-compressed by OpenImageIO."""
    import OpenImageIO as oiio

    import render

    codes = np.round(render.srgb_encode(np.clip(linear, 0, 1)) * 255).astype(np.uint8)
    spec = oiio.ImageSpec(linear.shape[1], linear.shape[0], 3, "uint8")
    spec.attribute("oiio:ColorSpace", "sRGB")
    spec.attribute("Compression", f"jpeg:{quality}")
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec) or not out.write_image(codes) or not out.close():
        raise SystemExit(f"{path}: OpenImageIO could not write the JPEG: {oiio.geterror()}")


def erode(mask: np.ndarray) -> np.ndarray:
    """The mask without the pixels next to (4-neighbours of) an unmasked one."""
    m = np.pad(mask, 1, constant_values=False)
    return m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--max-steps", type=int, help="solver steps per solve (default 60, 3 with --quick)")
    p.add_argument("--lamp", type=float, nargs="?", const=LAMP, default=None, metavar="SCALE",
                   help=f"the photograph's lamp SCALE x as bright as the file says (default {LAMP} when given "
                        f"without a value) and its scale fitted too")
    args = p.parse_args(argv)

    import jax.numpy as jnp

    import dipole
    import fit
    import render

    t0 = time.perf_counter()
    settings = fit_settings(args)
    size = 12 if args.quick else 32
    os.makedirs(args.out, exist_ok=True)
    scene_path = os.path.join(args.out, "fit_photo_scene.toml")
    with open(scene_path, "w") as f:
        f.write(scene_text(size, size, settings))
    scene = render.load_scene(scene_path, dtype=jnp.float32)

    # the photograph
    skim = dipole.presets["skimmilk"]
    sa_true, ss_true = np.asarray(skim.sigma_a, np.float64), np.asarray(skim.sigma_s, np.float64)
    truth = scene.with_material(MATERIAL, sigma_a=sa_true, sigma_s=ss_true).with_material("backdrop", **BACKDROP)
    nz = fit.make_nuisances([scene], 1, light_scale=True)  # every light: to brighten the lamp alone
    lamp_true = 1.0 if args.lamp is None else float(args.lamp)
    scales = np.array([lamp_true if lab.endswith("sphere") else 1.0 for lab in nz.lights])
    truth = nz.apply_to_scene(truth, {"log_light_scale": jnp.log(jnp.asarray(scales))})
    st = scene.settings
    radiance = np.asarray(render.render(truth.with_settings(spp=4 * st.spp, seed=st.seed + 1))) * GAINS
    exposure = 0.9 / float(radiance.max())
    target_path = os.path.join(args.out, "fit_photo_target.jpg")
    write_jpeg(target_path, exposure * radiance, JPEG_QUALITY)
    cover = fit.object_coverage(scene, [MATERIAL, "card"])
    mask_path = os.path.join(args.out, "fit_photo_mask.png")
    render.write_image(mask_path, np.repeat(erode(cover >= 1)[..., None], 3, axis=2).astype(np.float32))

    steps = args.max_steps or (3 if args.quick else 60)
    print(f"fit_photo: {size}x{size} px, spp {st.spp}, sss_samples {st.sss_samples}; target: skim milk at "
          f"{4 * st.spp} spp, exposure {exposure:.4g}, gains {GAINS.tolist()}, lamp x{lamp_true:g}, JPEG quality "
          f"{JPEG_QUALITY}; start: whole milk, every nuisance 1", flush=True)
    res = fit.fit_materials(scene, target_path, MATERIAL, mask=mask_path, init="wholemilk",
                            fit_exposure=True, fit_white_balance=True, fit_light_scale=args.lamp is not None,
                            max_steps=steps,
                            resample=0 if args.quick else 2, jacobian_keys=0 if args.quick else 4)
    out = report_fit("fit_photo", res, MATERIAL, sa_true, ss_true, args, scene_path, t0)
    rows = [("exposure", exposure, res.exposure[0], res.exposure_err[0]),
            ("gain R", GAINS[0], res.white_balance[0], res.white_balance_err[0]),
            ("gain B", GAINS[2], res.white_balance[2], res.white_balance_err[2])]
    if res.light_scale is not None:
        lamp = [k for k, lab in enumerate(res.lights) if lab.endswith("sphere")][0]
        rows.append((f"lamp {res.lights[lamp]}", lamp_true, res.light_scale[lamp], res.light_scale_err[lamp]))
    print(f"{'nuisance':18}{'true':>12}{'fitted':>12}{'+-':>10}{'error':>9}{'z':>7}")
    for name, tru, val, err in rows:
        print(f"{name:18}{tru:12.5g}{val:12.5g}{err:10.2g}{100 * (val / tru - 1):8.2f}%{(val - tru) / err:7.2f}")
    m = res.materials[MATERIAL]
    z = np.concatenate([(m.sigma_a - sa_true) / m.sigma_a_err, (m.sigma_s - ss_true) / m.sigma_s_err])
    print(f"fit_photo: coefficients within {np.max(np.abs(z)):.2f} standard errors of the truth "
          f"(sigma_a {', '.join(f'{100 * (v / t - 1):+.1f}%' for v, t in zip(m.sigma_a, sa_true))}; "
          f"sigma_s {', '.join(f'{100 * (v / t - 1):+.1f}%' for v, t in zip(m.sigma_s, ss_true))})", flush=True)
    return {**out, "target": target_path, "mask": mask_path, "scene": scene_path, "exposure": exposure, "z": z}


if __name__ == "__main__":
    script_main(main)
