"""Wall time of the whole-to-skim milk fit with the dipole: milk_sphere at SIZE x SIZE
(default 96), the scene's settings (16 spp, 32 sss samples, 4 light samples), float32,
target = skim milk rendered the ordinary way at 4x the spp with another seed, the fit
from whole milk with `fit.fit_materials`' defaults (Levenberg-Marquardt, noise-floor
stop, 2 re-freezing rounds, 4 Jacobian keys for the standard errors). Prints every step,
the summary and a one-line table; compilation included in "fit s".

    python benchmarks/fit_time.py              # 96x96
    python benchmarks/fit_time.py --size 48
    python benchmarks/fit_time.py --quick      # 24x24, 4 spp x 8 sss
"""

from __future__ import annotations

import os
import time

import _common as C  # noqa: E402


def main() -> None:
    p = C.parser(__doc__)
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--sss", type=int, default=32)
    args = p.parse_args()
    if args.quick:
        args.size, args.spp, args.sss = 24, 4, 8
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import dipole
    import fit
    import render

    machine = C.machine_line()
    scene = render.load_scene(os.path.join(C.SCENES_DIR, "milk_sphere.toml"), dtype=jnp.float32, spp=args.spp,
                              sss_samples=args.sss).with_camera(width=args.size, height=args.size)
    sk = dipole.presets["skimmilk"]
    t0 = time.perf_counter()
    target = np.asarray(render.render(scene.with_settings(spp=4 * args.spp).with_material(
        "milk", sigma_a=sk.sigma_a, sigma_s=sk.sigma_s), jax.random.key(12345)))
    t_target = time.perf_counter() - t0
    res = fit.fit_materials(scene, target, "milk", init="wholemilk", on_step=lambda s: print(s.line(), flush=True))
    print(res.summary())
    m = res.materials["milk"]
    za = (m.sigma_a - sk.sigma_a) / m.sigma_a_err
    zs = (m.sigma_s - sk.sigma_s) / m.sigma_s_err
    rows = [[f"{args.size}x{args.size}", f"{args.spp} x {args.sss}", res.num_steps, len(res.stages),
             f"{res.time_s:.0f}", f"{res.step_time_s:.2f}",
             " ".join(f"{v:+.1f}" for v in np.concatenate([za, zs])), f"{t_target:.0f}"]]
    text = (f"whole-to-skim milk fit, {machine}\n\n"
            + C.table(["image", "spp x sss", "steps", "solves", "fit s (incl. compile)", "s per step",
                       "z sigma_a RGB, sigma_s RGB", "target render s"], rows) + "\n")
    print(text)
    C.write_text(f"fit_time_{args.size}.md", text)


if __name__ == "__main__":
    main()
