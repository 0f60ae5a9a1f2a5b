"""Coverage of the fit's standard errors: over independent target/fit seeds of a small
inverse crime, how often the truth lies within 1 and 2 standard errors.

The case: milk_sphere (sky and one round lamp) filled with skim milk, SIZE x SIZE px,
the fit at --spp spp x --sss BSSRDF samples x 1 light sample (float32), the target
rendered the ordinary way at --target-spp x --target-sss with seed s, the fit with key
1000 + s, starting from the scene's whole milk (sigma_s 3.6x too large). For each seed
all six coefficients count (those whose standard error is infinite, i.e. reported as
undetermined, are counted apart): z = (fitted - true) / standard error. Compared: the standard errors
`fit_materials` reports (Jacobians at `--jacobian-keys` other keys, Jacobian noise
removed, sandwich with render, target and model error) and the fixed-key Gauss-Newton
formula s^2 (J_0^T J_0)^-1 (`FitResult.budget.fixed_key_cov`). A Gaussian estimate
with honest errors has 68.3% within 1 and 95.4% within 2; the binomial error of an
observed rate p over n coefficients is sqrt(p (1 - p) / n) (coefficients of one fit are
correlated, so the true spread is somewhat larger).

    python benchmarks/fit_coverage.py                  # 24 seeds, 16x16, fit and target 16 spp x 32 sss
    python benchmarks/fit_coverage.py --seeds 40 --size 24
    python benchmarks/fit_coverage.py --quick          # 3 seeds

Prints the table, writes benchmarks/out/fit_coverage.md and .json.
"""

from __future__ import annotations

import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)


def coverage_run(n_seeds: int, size: int, spp: int, sss: int, target_spp: int, target_sss: int,
                 jacobian_keys: int = 4, first_seed: int = 0, preset: str = "skimmilk", log=None):
    """z-scores (n_seeds, 6) of the reported and of the fixed-key standard errors."""
    import os

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import dipole
    import fit
    import render

    scene = render.load_scene(os.path.join(C.SCENES_DIR, "milk_sphere.toml"), dtype=jnp.float32, spp=spp,
                              sss_samples=sss, light_samples=1).with_camera(width=size, height=size)
    p = dipole.preset(preset)
    truth = np.concatenate([p.sigma_a, p.sigma_s])
    tscene = scene.with_settings(spp=target_spp, sss_samples=target_sss).with_material("milk", sigma_a=p.sigma_a, sigma_s=p.sigma_s)
    z_new, z_old, rows = [], [], []
    for s in range(first_seed, first_seed + n_seeds):
        t0 = time.perf_counter()
        target = np.asarray(render.render(tscene, jax.random.key(s)))
        res = fit.fit_materials(scene, target, "milk", key=jax.random.key(1000 + s),
                                jacobian_keys=jacobian_keys)
        m = res.materials["milk"]
        val = np.concatenate([m.sigma_a, m.sigma_s])
        err = np.concatenate([m.sigma_a_err, m.sigma_s_err])
        # fixed-key errors, propagated like the reported ones (log-parameters -> 1/mm)
        idx = {n: i for i, n in enumerate(res.param_names)}
        order = [idx[f"log_sigma_{k}[milk][{c}]"] for k in "as" for c in "RGB"]
        old = val * np.sqrt(np.diag(res.budget.fixed_key_cov)[order])
        z_new.append((val - truth) / err)
        z_old.append((val - truth) / old)
        b = res.budget
        rows.append(dict(seed=s, time_s=time.perf_counter() - t0, steps=res.num_steps, z=z_new[-1].tolist(),
                         z_fixed_key=z_old[-1].tolist(), render=b.render, target=b.target, model=b.model))
        if log:
            log(f"seed {s}: {res.num_steps} steps, {rows[-1]['time_s']:.0f} s, z {np.round(z_new[-1], 2)}, "
                f"fixed-key z {np.round(z_old[-1], 2)}")
    return np.array(z_new), np.array(z_old), rows


def rates(z):
    import numpy as np

    a = np.abs(np.asarray(z)).ravel()
    a = a[np.isfinite(a) & (a != 0)]  # an infinite standard error (z = 0) says "undetermined": not counted
    n = a.size
    out = []
    for k in (1, 2):
        p = float(np.mean(a < k))
        out.append((p, float(np.sqrt(max(p * (1 - p), 1e-12) / n))))
    return out, n


def main() -> None:
    import sys

    import numpy as np

    p = C.parser(__doc__)
    p.add_argument("--seeds", type=int, default=24)
    p.add_argument("--size", type=int, default=16)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--sss", type=int, default=32)
    p.add_argument("--target-spp", type=int, default=16)
    p.add_argument("--target-sss", type=int, default=32)
    p.add_argument("--jacobian-keys", type=int, default=4)
    args = p.parse_args()
    if args.quick:
        args.seeds = 3
    t0 = time.perf_counter()
    zn, zo, rows = coverage_run(args.seeds, args.size, args.spp, args.sss, args.target_spp, args.target_sss, args.jacobian_keys,
                                log=lambda s: print(s, file=sys.stderr, flush=True))
    table = []
    for name, z in ((f"reported (Jacobians at {args.jacobian_keys} more keys, sandwich)", zn),
                    ("fixed-key Gauss-Newton s^2 (J^T J)^-1", zo)):
        (r1, e1), (r2, e2) = rates(z)[0]
        n = rates(z)[1]
        n_inf = int(np.sum(~np.isfinite(np.abs(z)) | (z == 0)))
        table.append([name, n, n_inf, f"{100 * r1:.0f} +- {100 * e1:.0f}%", f"{100 * r2:.0f} +- {100 * e2:.0f}%"])
    text = (f"milk_sphere, skim milk, {args.size}x{args.size} px, fit {args.spp} spp x {args.sss} sss, target "
            f"{args.target_spp} spp x {args.target_sss} sss, {args.seeds} seeds, {time.perf_counter() - t0:.0f} s; {C.machine_line()}\n\n"
            + C.table(["standard errors", "coefficients", "undetermined", "|z| < 1 (68%)", "|z| < 2 (95%)"], table) + "\n")
    print(text)
    C.write_text("fit_coverage.md", text)
    C.write_json("fit_coverage.json", rows)


if __name__ == "__main__":
    main()
