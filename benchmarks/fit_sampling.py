"""The fitter chooses its sampling: the inverse crime of issue 17 with the fit's defaults.

milk_sphere (a 20 mm sphere under a sky and one round lamp) at SIZE x SIZE (default 96),
float32, the scene's settings (16 spp, 32 sss samples, 4 light samples); the truth is
whole milk with sigma_a x 1.5 and sigma_s x 0.7 (blue sigma_a 0.021, sigma_s 2.64 1/mm);
the target is that truth rendered the ordinary way at --target-spp (256) with another
seed; the fit starts from the whole-milk preset with `fit.fit_materials`' defaults and
``sampling="auto"`` (what `glassmilk fit` does when --spp / --sss-samples are not given:
the fitter raises spp per stage until its render noise is 0.5 x the target's, within the
default budget of 600 s). Prints per coefficient truth, fit, standard error, z, and per
solve the spp / sss used, render noise / target noise and time; compilation included.

    python benchmarks/fit_sampling.py                 # 96x96, target 256 spp
    python benchmarks/fit_sampling.py --budget 1200
    python benchmarks/fit_sampling.py --quick         # 24x24, 4 spp x 8 sss x 1 light sample, target 64 spp

Writes benchmarks/out/fit_sampling_SIZE.md.
"""

from __future__ import annotations

import os
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)

SA_SCALE, SS_SCALE = 1.5, 0.7


def truth():
    import numpy as np

    import dipole

    p = dipole.preset("wholemilk")
    return np.asarray(p.sigma_a) * SA_SCALE, np.asarray(p.sigma_s) * SS_SCALE


def run_case(size: int, target_spp: int, target_seed: int, fit_seed: int | None = None, spp: int | None = None,
             sss: int | None = None, light_samples: int | None = None, log=None, **fit_kw):
    """(FitResult, z (6,): sigma_a RGB then sigma_s RGB, target render seconds) of the
    case at `size`, the fit with ``sampling="auto"`` and `fit_kw`."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import fit
    import render

    over = {k: v for k, v in (("spp", spp), ("sss_samples", sss), ("light_samples", light_samples)) if v is not None}
    scene = render.load_scene(os.path.join(C.SCENES_DIR, "milk_sphere.toml"), dtype=jnp.float32,
                              **over).with_camera(width=size, height=size)
    sa, ss = truth()
    t0 = time.perf_counter()
    target = np.asarray(render.render(scene.with_settings(spp=target_spp).with_material("milk", sigma_a=sa, sigma_s=ss),
                                      jax.random.key(target_seed)))
    t_target = time.perf_counter() - t0
    key = None if fit_seed is None else jax.random.key(fit_seed)
    res = fit.fit_materials(scene, target, "milk", init="wholemilk", key=key, sampling="auto",
                            on_step=(lambda s: log(s.line())) if log else None, **fit_kw)
    m = res.materials["milk"]
    z = np.concatenate([(m.sigma_a - sa) / m.sigma_a_err, (m.sigma_s - ss) / m.sigma_s_err])
    return res, z, t_target


def main() -> None:
    p = C.parser(__doc__)
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--target-spp", type=int, default=256)
    p.add_argument("--budget", type=float, default=None, help="the fit's budget in seconds (default: the fitter's)")
    args = p.parse_args()
    extra = {}
    if args.quick:
        args.size, args.target_spp = 24, 64
        extra = dict(spp=4, sss=8, light_samples=1)
    kw = {} if args.budget is None else {"budget": args.budget}
    machine = C.machine_line()
    res, z, t_target = run_case(args.size, args.target_spp, 12345, log=lambda s: print(s, flush=True), **extra, **kw)
    print(res.summary())
    import numpy as np

    sa, ss = truth()
    m = res.materials["milk"]
    rows = []
    for i, (name, tv, fv, ev) in enumerate(
            [(f"sigma_a {c}", sa[j], m.sigma_a[j], m.sigma_a_err[j]) for j, c in enumerate("RGB")]
            + [(f"sigma_s {c}", ss[j], m.sigma_s[j], m.sigma_s_err[j]) for j, c in enumerate("RGB")]):
        rows.append([name, f"{tv:.4g}", f"{fv:.4g}", f"{ev:.2g}", f"{z[i]:+.2f}"])
    solves = [[r.solve, f"1/{r.downsample}", f"{r.spp}{' (chosen)' if r.chosen else ''}", r.sss_samples,
               f"{r.ratio:.2f} ({r.ratio_source})" if r.ratio == r.ratio and r.ratio_source else "-",
               f"{r.time_s:.0f}", f"{r.elapsed_s:.0f}"] for r in res.sampling.rows]
    und = res.undetermined_directions()
    budget = res.sampling.budget
    text = (f"fit_sampling {args.size}x{args.size}, target {args.target_spp} spp (seed 12345), {machine}\n\n"
            + C.table(["coefficient (1/mm)", "truth", "fit", "SE", "z"], rows) + "\n\n"
            + C.table(["solve", "resolution", "spp", "sss", "render noise / target noise", "s", "s spent"], solves)
            + f"\n\nmax |z| {np.max(np.abs(z)):.2f}; fit {res.time_s:.0f} s (compilation included) of a budget of "
            + (f"{budget:.0f} s" if budget is not None else "none")
            + f"; {res.num_steps} steps; target render {t_target:.0f} s; "
            + (f"{len(und)} undetermined direction(s): " + "; ".join(d for _, d in und) if und else "no undetermined direction")
            + "\n" + "\n".join(res.sampling.notes) + "\n")
    print(text)
    C.write_text(f"fit_sampling_{args.size}.md", text)


if __name__ == "__main__":
    main()
