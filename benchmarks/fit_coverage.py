"""Coverage of the fit's standard errors: over independent target/fit seeds of a small
inverse crime, how often the truth lies within 1 and 2 standard errors.

The case: milk_sphere (sky and one round lamp) filled with skim milk, SIZE x SIZE px,
the fit at --spp spp x --sss BSSRDF samples x 1 light sample (float32), the target
rendered the ordinary way at --target-spp x --target-sss with seed s, the fit with key
1000 + s, starting from the scene's whole milk (sigma_s 3.6x too large). For each seed
all six coefficients count (those whose standard error is infinite, i.e. reported as
undetermined, are counted apart). Compared: the estimate `fit_materials` reports (the
root of the fit's equation decorrelated over the fit's key and `--jacobian-keys` others,
with its sandwich errors, `fit._uncertainty`), and the fixed-key minimum it starts from
(the previous estimate) with its own sandwich errors and with the fixed-key Gauss-Newton
formula s^2 (J_0^T J_0)^-1 (`FitResult.budget`). z is taken in log-parameters, the
covariance's own space, (log fitted - log true) / SE(log), and in 1/mm by the delta
method, (fitted - true) / (fitted SE(log)). A Gaussian estimate with honest errors has
68.3% within 1 and 95.4% within 2; the binomial error of an observed rate p over n
coefficients is sqrt(p (1 - p) / n) (coefficients of one fit are correlated, so the
true spread is somewhat larger). A second table gives per coefficient the mean
relative error and the mean z of both estimates.

    python benchmarks/fit_coverage.py                  # 24 seeds, 16x16, fit and target 16 spp x 32 sss
    python benchmarks/fit_coverage.py --seeds 40 --size 24
    python benchmarks/fit_coverage.py --quick          # 3 seeds
    python benchmarks/fit_coverage.py --from-json benchmarks/out/fit_coverage.json   # the tables again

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
    z_new, z_old, z_prev, rows = [], [], [], []
    for s in range(first_seed, first_seed + n_seeds):
        t0 = time.perf_counter()
        target = np.asarray(render.render(tscene, jax.random.key(s)))
        res = fit.fit_materials(scene, target, "milk", key=jax.random.key(1000 + s),
                                jacobian_keys=jacobian_keys)
        m = res.materials["milk"]
        val = np.concatenate([m.sigma_a, m.sigma_s])
        err = np.concatenate([m.sigma_a_err, m.sigma_s_err])
        idx = {n: i for i, n in enumerate(res.param_names)}
        order = [idx[f"log_sigma_{k}[milk][{c}]"] for k in "as" for c in "RGB"]
        b = res.budget
        # the fixed-key fit's own value (before the decorrelated steps) with its sandwich
        # errors and with the fixed-key formula (log-parameters -> 1/mm)
        val0 = np.exp(b.fixed_key_value[order]) if b.fixed_key_value is not None else val
        prev = val0 * np.sqrt(np.diag(b.fixed_key_sandwich_cov if b.fixed_key_sandwich_cov is not None
                                      else res.covariance)[order])
        old = val0 * np.sqrt(np.diag(b.fixed_key_cov)[order])
        z_new.append((val - truth) / err)
        z_prev.append((val0 - truth) / prev)
        z_old.append((val0 - truth) / old)
        rows.append(dict(seed=s, time_s=time.perf_counter() - t0, steps=res.num_steps, value=val.tolist(),
                         err=err.tolist(), fixed_key_value=val0.tolist(), fixed_key_err=prev.tolist(),
                         fixed_key_formula_err=old.tolist(),
                         truth=truth.tolist(), z=z_new[-1].tolist(), z_fixed_key_sandwich=z_prev[-1].tolist(),
                         z_fixed_key=z_old[-1].tolist(), decorrelated=[list(t) for t in b.decorrelated],
                         render=b.render, target=b.target, model=b.model))
        if log:
            log(f"seed {s}: {res.num_steps} steps, {rows[-1]['time_s']:.0f} s, z {np.round(z_new[-1], 2)}, "
                f"fixed-key value z {np.round(z_prev[-1], 2)}, decorrelated rounds (loss, step in SE) "
                f"{[(round(a, 5), round(c, 2)) for a, c in b.decorrelated]}")
    return np.array(z_new), np.array(z_old), rows, np.array(z_prev)


def z_scores(rows) -> dict:
    """z-scores (seeds, 6) of the three estimates, in log-parameters (the covariance's own
    space: (log fitted - log true) / SE(log)) and in 1/mm by the delta method
    ((fitted - true) / (fitted SE(log)), what the summary prints)."""
    import numpy as np

    tr = np.array(rows[0]["truth"])
    out = {"log": {}, "linear": {}}
    for k, vkey, ekey in (("reported", "value", "err"), ("fixed_key", "fixed_key_value", "fixed_key_err"),
                          ("formula", "fixed_key_value", "fixed_key_formula_err")):
        v = np.array([r[vkey] for r in rows])
        if ekey in rows[0]:
            e = np.array([r[ekey] for r in rows])
        else:  # a run from before fixed_key_formula_err was recorded: from its z
            e = (v - tr) / np.array([r["z_fixed_key"] for r in rows])
        with np.errstate(divide="ignore", invalid="ignore"):
            out["linear"][k] = (v - tr) / e
            out["log"][k] = np.log(v / tr) / (e / v)
    return out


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
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--out", default="fit_coverage", help="name of the .md / .json written under benchmarks/out")
    p.add_argument("--from-json", help="print the tables of a earlier run's .json instead of running")
    args = p.parse_args()
    if args.quick:
        args.seeds = 3
    t0 = time.perf_counter()
    if args.from_json:
        import json

        with open(args.from_json) as f:
            rows = json.load(f)
        args.seeds = len(rows)
    else:
        rows = coverage_run(args.seeds, args.size, args.spp, args.sss, args.target_spp, args.target_sss,
                            args.jacobian_keys, first_seed=args.first_seed,
                            log=lambda s: print(s, file=sys.stderr, flush=True))[2]
    zs = z_scores(rows)
    table = []
    names = {"reported": f"reported (root of the equation decorrelated over {args.jacobian_keys + 1} keys, sandwich)",
             "fixed_key": f"fixed-key minimum, sandwich at {args.jacobian_keys + 1} keys (the previous estimate)",
             "formula": "fixed-key minimum, Gauss-Newton s^2 (J_0^T J_0)^-1"}
    for space in ("log", "linear"):
        for k, name in names.items():
            z = zs[space][k]
            ((r1, e1), (r2, e2)), n = rates(z)
            n_inf = int(np.sum(~np.isfinite(np.abs(z)) | (z == 0)))
            table.append([name, space, n, n_inf, f"{100 * r1:.0f} +- {100 * e1:.0f}%", f"{100 * r2:.0f} +- {100 * e2:.0f}%"])
    ln, lp = zs["log"]["reported"], zs["log"]["fixed_key"]
    # per coefficient: the mean relative error (fitted / true - 1) and the mean z over the seeds
    coef = [f"sigma_{k} {c}" for k in "as" for c in "RGB"]
    v = np.array([r["value"] for r in rows])
    v0 = np.array([r["fixed_key_value"] for r in rows])
    tr = np.array(rows[0]["truth"])
    n = len(rows)
    bias = []
    for j, c in enumerate(coef):
        e, e0 = v[:, j] / tr[j] - 1, v0[:, j] / tr[j] - 1
        bias.append([c, f"{100 * e0.mean():+.1f} +- {100 * e0.std(ddof=1) / np.sqrt(n):.1f}%",
                     f"{np.mean(lp[:, j]):+.2f}", f"{100 * e.mean():+.1f} +- {100 * e.std(ddof=1) / np.sqrt(n):.1f}%",
                     f"{np.mean(ln[:, j]):+.2f}"])
    text = (f"milk_sphere, skim milk, {args.size}x{args.size} px, fit {args.spp} spp x {args.sss} sss, target "
            f"{args.target_spp} spp x {args.target_sss} sss, {args.seeds} seeds, {time.perf_counter() - t0:.0f} s; {C.machine_line()}\n\n"
            + C.table(["standard errors", "z in", "coefficients", "undetermined", "|z| < 1 (68%)", "|z| < 2 (95%)"], table) + "\n\n"
            + C.table(["coefficient", "fixed-key minimum: mean error", "mean z (log)", "reported: mean error", "mean z (log)"], bias) + "\n")
    print(text)
    C.write_text(f"{args.out}.md", text)
    if not args.from_json:
        C.write_json(f"{args.out}.json", rows)


if __name__ == "__main__":
    main()
