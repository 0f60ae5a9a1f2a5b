"""What the random-walk acceptance fit against Mitsuba's milk_sphere reference needs: the
standard errors a fit would have, predicted from the random walk's own Jacobian and noise
at the measured coefficients, and the samples (and time) the acceptance would take.

    python benchmarks/fit_random_walk_budget.py [--pool 4] [--spp 1024] [--keys 3] [--chunk-size 64]

At Jensen's measured whole-milk coefficients (Mitsuba's media are isotropic: g = 0,
sigma_s = sigma_s'), milk_sphere is rendered with the random walk at 1/(8 pool)
resolution (the resolution of `tests/data/milk_sphere_volpath_x8.exr` pooled `--pool` x
`--pool`), `--keys` independent keys of `--spp` walks per pixel, each with its forward-mode
Jacobian in the fit's unknowns (log sigma_a, log sigma_s per channel; sampling frozen at
the truth, as a fit freezes it). From them, in the fit's residual units (relative to the
target's mean):

- the walk's noise per residual at `--spp` (variance over the keys), and the target's
  (Mitsuba's 8x8-block noise from its notes, divided by the pooling);
- the sandwich covariance of a least-squares fit at the truth,
  (A^T A)^-1 A^T diag(v) A (A^T A)^-1, A the mean Jacobian over the keys, for
  v = the target's noise alone and for v = the walk's noise at S walks per pixel;
- the walks per pixel S at which the walk's part of the standard error of sigma_s' is
  5 % / 2 in every channel (so that a fit lands within the acceptance's 5 % with about
  95 % probability, the target's part aside), and the time of one render and one
  Jacobian at that S on this machine (measured at `--spp`, scaled linearly).

Timings are after compilation, on whatever load the machine has (printed).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import ROOT, machine_line, parser  # noqa: E402

MITSUBA_BLOCK8_NOISE = 0.00860  # tests/data/milk_sphere_volpath.noise.txt: block8x8 relative_to_mean


def main():
    p = parser(__doc__)
    p.add_argument("--pool", type=int, default=4)
    p.add_argument("--spp", type=int, default=1024)
    p.add_argument("--keys", type=int, default=3)
    p.add_argument("--chunk-size", type=int, default=64)
    args = p.parse_args()
    if args.quick:
        args.pool, args.spp, args.keys = 4, 64, 2

    import jax
    import jax.numpy as jnp

    import dipole
    import render
    from render._image_io import read_image
    from render._metrics import block_average

    print(machine_line())
    ref = np.asarray(read_image(os.path.join(ROOT, "tests", "data", "milk_sphere_volpath_x8.exr")), np.float64)
    if args.pool > 1:
        ref = block_average(ref, args.pool)
    h, w = ref.shape[:2]
    pre = dipole.presets["wholemilk"]
    sa = np.asarray(pre.sigma_a, np.float64)
    sp = np.asarray(pre.sigma_s * (1 - pre.g), np.float64)
    scene = render.load_scene(os.path.join(ROOT, "examples", "scenes", "milk_sphere.toml"), dtype=jnp.float32,
                              sss_model="random_walk", spp=args.spp, chunk_size=args.chunk_size)
    scene = scene.with_camera(width=w, height=h).with_material("milk", sigma_a=sa, sigma_s=sp, g=np.zeros(3))
    scene = scene.with_frozen_sampling()
    mean_t = float(np.mean(ref))

    def img(theta, key):
        s = scene.with_material("milk", sigma_a=jnp.exp(theta[:3]), sigma_s=jnp.exp(theta[3:]))
        return render.render(s, key).reshape(-1) / mean_t

    theta0 = jnp.asarray(np.log(np.concatenate([sa, sp])), jnp.float32)
    f = jax.jit(img)
    jac = jax.jit(jax.jacfwd(img))
    t0 = time.perf_counter()
    jax.block_until_ready(f(theta0, jax.random.key(100)))
    t_c1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(jac(theta0, jax.random.key(100)))
    t_c2 = time.perf_counter() - t0
    ys, Js, tr, tj = [], [], [], []
    for k in range(args.keys):
        key = jax.random.key(1 + k)
        t0 = time.perf_counter()
        ys.append(np.asarray(jax.block_until_ready(f(theta0, key)), np.float64))
        tr.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        Js.append(np.asarray(jax.block_until_ready(jac(theta0, key)), np.float64))
        tj.append(time.perf_counter() - t0)
    Y, J = np.stack(ys), np.stack(Js)
    t_render, t_jac = float(np.median(tr)), float(np.median(tj))
    print(f"milk_sphere random walk {w}x{h} px (pool {args.pool}), {args.spp} walks/px, {args.keys} keys, "
          f"chunk {args.chunk_size}: compile {t_c1:.0f} s + {t_c2:.0f} s (Jacobian); render {t_render:.1f} s, "
          f"render + Jacobian {t_jac:.1f} s")
    rel_mean = Y.mean(0)
    target = ref.reshape(-1) / mean_t
    var_e = Y.var(0, ddof=1)  # one render at args.spp
    on = target > 0
    noise_walk = np.sqrt(np.mean(var_e[on]))
    sphere = var_e > 0
    print(f"walk's noise per residual at {args.spp} walks/px: {100 * noise_walk:.2f} % (rms over all residuals), "
          f"{100 * np.sqrt(np.mean(var_e[sphere])):.2f} % over the {int(sphere.sum())} residuals the sphere "
          f"covers; mean image against Mitsuba's: {100 * (rel_mean.mean() / target.mean() - 1):+.2f} %")
    var_t = np.full_like(var_e, (MITSUBA_BLOCK8_NOISE / args.pool) ** 2)
    var_t[~sphere] = 0.0  # the sky: no noise in either render
    A = J.mean(0)
    jn = np.sqrt(np.mean(J.var(0, ddof=1), axis=0) / args.keys) / np.sqrt(np.mean(A**2, axis=0))
    print("Jacobian noise (mean over keys, rms relative to rms column): " + ", ".join(f"{x:.2f}" for x in jn))
    AtA_inv = np.linalg.inv(A.T @ A)

    def cov(v):
        return AtA_inv @ (A.T * v) @ A @ AtA_inv

    se_t = np.sqrt(np.diag(cov(var_t)))
    se_e = np.sqrt(np.diag(cov(var_e)))  # the walk's part at args.spp
    names = [f"sigma_a {c}" for c in "RGB"] + [f"sigma_s' {c}" for c in "RGB"]
    need = (se_e[3:] / 0.025) ** 2 * args.spp
    print("\n| unknown | SE from Mitsuba's noise | SE from the walk's noise at "
          f"{args.spp} walks/px | walks/px for a walk SE of 2.5 % |")
    print("|---|---|---|---|")
    for i, n in enumerate(names):
        s_need = f"{need[i - 3]:.3g}" if i >= 3 else ""
        print(f"| {n} | {100 * se_t[i]:.2f} % | {100 * se_e[i]:.1f} % | {s_need} |")
    S = float(np.max(need))
    print(f"\nwalks per pixel for sigma_s' to 2.5 % (walk's noise only, every channel): {S:.3g}; at the rate "
          f"measured here one render takes {t_render * S / args.spp:.3g} s and one render + Jacobian "
          f"{t_jac * S / args.spp:.3g} s ({t_jac * S / args.spp / 3600:.2g} h)")


if __name__ == "__main__":
    main()
