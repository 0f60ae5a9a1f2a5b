"""Mutation check: one-line physics mutations that the default test run must catch.

    python tests/mutants.py                 # every mutant, prints the table
    python tests/mutants.py --check         # only check that every snippet is found once
    python tests/mutants.py NAME [NAME ...] # some mutants
    python tests/mutants.py --list

Each mutant replaces one exact source snippet (`old`, which must occur exactly once in
its file) by `new`, in a temporary copy of the repository (the working files are never
touched), and runs the default-run tests named for it there (`pytest -n 0 -x -m "not
slow"` with PYTHONPATH and the working directory set to the copy). A mutant is killed
when pytest reports a test failure (exit status 1). Any other outcome fails this script:
a mutant that survives, a snippet that is missing or ambiguous (the code moved: point the
snippet at the new source, in MUTANTS below), or tests that do not run (exit 2-5).

The table it prints (markdown) is the one in docs/testing.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # relative to the repository root
    old: str  # exact snippet, unique in the file
    new: str
    tests: tuple[str, ...]  # pytest node ids (default run) expected to kill it
    what: str


F = "dipole/_fresnel.py"
P = "dipole/_profile.py"
S = "dipole/_sampling.py"
SI = "dipole/_single.py"
B = "render/_bssrdf.py"
L = "render/_lights.py"
I = "render/_integrator.py"
TF = "tests/test_fresnel.py"
TP = "tests/test_dipole_profile.py"
TS = "tests/test_dipole_sampling.py"
TSI = "tests/test_dipole_single.py"
TR = "tests/test_render_translucent.py"
TRF = "tests/test_render_forward.py"
TX = "tests/test_extremes.py"
TT = "tests/test_trace.py"

MUTANTS: tuple[Mutant, ...] = (
    Mutant("fresnel_rs_sign", F, "r_s = (c - eta_seen * cos_t)", "r_s = (c + eta_seen * cos_t)",
           (f"{TF}::test_normal_incidence",), "sign of the s-polarised numerator"),
    Mutant("fresnel_rp_sign", F, "r_p = (eta_seen * c - cos_t)", "r_p = (eta_seen * c + cos_t)",
           (f"{TF}::test_brewster",), "sign of the p-polarised numerator"),
    Mutant("fresnel_tir_zero", F, "reflectance = jnp.where(ok, 0.5 * (r_s * r_s + r_p * r_p), 1)",
           "reflectance = jnp.where(ok, 0.5 * (r_s * r_s + r_p * r_p), 0)",
           (f"{TF}::test_total_internal_reflection",), "total internal reflection reflects nothing"),
    Mutant("fresnel_eta_not_inverted_leaving", F, "eta_seen = jnp.where(leaving, 1 / eta, eta)",
           "eta_seen = jnp.where(leaving, eta, eta)",
           (f"{TF}::test_reciprocity", f"{TF}::test_total_internal_reflection"),
           "light leaving the medium sees eta instead of 1/eta"),
    Mutant("integrator_eta_inverted", I, "R, cos_t, _ = dipole.fresnel_dielectric(jnp.abs(cos_dn), n2 / n1)",
           "R, cos_t, _ = dipole.fresnel_dielectric(jnp.abs(cos_dn), n1 / n2)",
           (f"{TT}::test_tir_beyond_the_critical_angle",),
           "eta inverted at the camera path's dielectric interface"),
    Mutant("refraction_direction_sign", I, "return normalize(eta_rel * d + (eta_rel * cos_i - cos_t) * n_facing)",
           "return normalize(eta_rel * d + (eta_rel * cos_i + cos_t) * n_facing)",
           (f"{TT}::test_glass_sphere_centre_pixel",), "refracted direction (Snell) wrong"),
    Mutant("beer_lambert_factor_2", I, "thr = st.thr * jnp.exp(-ext * t)", "thr = st.thr * jnp.exp(-2 * ext * t)",
           (f"{TX}::test_sphere_light_seen_through_an_absorbing_medium",),
           "Beer-Lambert absorption doubled along camera paths"),
    Mutant("beer_lambert_last_segment_dropped", I,
           "st.thr * jnp.exp(-ext * t_l) * scene.sphere_lights.radiance[li]",
           "st.thr * scene.sphere_lights.radiance[li]",
           (f"{TX}::test_sphere_light_seen_through_an_absorbing_medium",),
           "no absorption on the segment that ends on a light"),
    Mutant("shadow_rays_ignore_spheres", L, "    return hit.t >= dist",
           "    return (hit.t >= dist) | (hit.slot < layout(scene.structure).counts[0])",
           (f"{TRF}::test_point_light_on_a_diffuse_plane_by_hand",),
           "shadow rays from diffuse surfaces pass through spheres"),
    Mutant("sphere_light_solid_angle_halved", L, "solid = 2 * jnp.pi * jnp.where(outside, one_minus_cos, 2.0)",
           "solid = jnp.pi * jnp.where(outside, one_minus_cos, 2.0)",
           (f"{TRF}::test_sphere_light_on_a_diffuse_plane_by_hand",), "sphere light's cone solid angle / 2"),
    Mutant("point_light_inverse_distance", L, "lis.append(safe_div(pl.intensity, d2[:, None]))",
           "lis.append(safe_div(pl.intensity, jnp.sqrt(d2)[:, None]))",
           (f"{TRF}::test_point_light_on_a_diffuse_plane_by_hand",), "point light falls off as 1/r, not 1/r^2"),
    Mutant("dipole_4pi", P, "return c.alpha_prime / (4 * math.pi) * total",
           "return c.alpha_prime / (2 * math.pi) * total",
           (f"{TP}::test_closed_form_matches_numerical_integral_for_every_preset",), "R_d(r)'s 1/(4 pi) -> 1/(2 pi)"),
    Mutant("dipole_virtual_source_height", P, "z_v = z_r * (1 + (4 / 3) * big_a)", "z_v = z_r * (1 + (2 / 3) * big_a)",
           (f"{TP}::test_coefficients_definitions",), "virtual source at z_r + 2AD instead of z_r + 4AD"),
    Mutant("dipole_sigma_tr_no_3", P, "sigma_tr = sigma_t_prime_safe * safe_sqrt(3 * one_minus_alpha_prime)",
           "sigma_tr = sigma_t_prime_safe * safe_sqrt(one_minus_alpha_prime)",
           (f"{TP}::test_coefficients_definitions",), "sigma_tr = sqrt(sigma_a sigma_t') (factor 3 lost)"),
    Mutant("reduced_scattering_sign", P, "sigma_s_prime = sigma_s * (1 - g)", "sigma_s_prime = sigma_s * (1 + g)",
           (f"{TP}::test_coefficients_definitions",), "sigma_s' = sigma_s (1 + g)"),
    Mutant("radius_pdf_off_1pct", S, "pdf = density / (2 * math.pi * (t.mass_r + t.mass_v))",
           "pdf = density / (1.01 * 2 * math.pi * (t.mass_r + t.mass_v))",
           (f"{TS}::test_pdf_integrates_to_one",), "the radius-sampling pdf 1% low"),
    Mutant("probe_pdf_off_5pct", B, "pdf = pdf + pa * jnp.mean(pc) * jnp.abs(dot(n_i, axis))",
           "pdf = pdf + 1.05 * pa * jnp.mean(pc) * jnp.abs(dot(n_i, axis))",
           (f"{TR}::test_slab_matches_closed_form_total_diffuse_reflectance",),
           "the probe point's pdf 5% high in the renderer"),
    Mutant("beam_mask_inverted", L, "return jnp.where(dot(perp, perp) < dl.beam_radius**2, 1.0, 0.0)",
           "return jnp.where(dot(perp, perp) > dl.beam_radius**2, 1.0, 0.0)",
           ("tests/test_beam.py::test_power_entering_the_slab_is_E_pi_R2_Ft",),
           "a beam lights the outside of its cylinder instead of the inside"),
    Mutant("hg_asymmetry_sign", SI, "denom = jnp.maximum(1 + g * g - 2 * g * cos_theta",
           "denom = jnp.maximum(1 + g * g + 2 * g * cos_theta",
           (f"{TSI}::test_hg_sign_convention",), "Henyey-Greenstein g sign flipped"),
    Mutant("scatter_distance_pdf_factor", SI, "return sigma_t * jnp.exp(-sigma_t * s)",
           "return sigma_t * jnp.exp(-2 * sigma_t * s)",
           (f"{TSI}::test_scatter_distance_sampling",), "free-flight pdf exponent doubled"),
    Mutant("single_refraction_jacobian_dropped", B,
           "f = f * jnp.where(ok, cos_i / jnp.where(ok, cos_ti, 1.0), 0.0) / (eta_l * eta_l)",
           "f = f / (eta_l * eta_l)",
           (f"{TR}::test_dipole_against_volumetric_reference[milk_sphere-0]",),
           "single scattering without the radiance Jacobian of refraction"),
    Mutant("diffusion_exit_fresnel_dropped", B, "    scale = ft_o / jnp.pi\n",
           "    scale = 1 / jnp.pi\n",
           (f"{TR}::test_slab_matches_closed_form_total_diffuse_reflectance[0-70.0]",),
           "the BSSRDF's exit Fresnel transmittance F_t(x_o) dropped"),
    Mutant("diffusion_eta_inverted", B, "    eta = ior / n_out\n    cos_o = jnp.clip(dot(ev.wo, ev.n), 0, 1)\n    ft_o",
           "    eta = n_out / ior\n    cos_o = jnp.clip(dot(ev.wo, ev.n), 0, 1)\n    ft_o",
           (f"{TR}::test_slab_matches_closed_form_total_diffuse_reflectance",),
           "eta inverted at the diffusion term's call site"),
    Mutant("walk_nee_cos_y_dropped", "render/_random_walk.py",
           "f = T * _connect.area_factor(c, nn) * _connect.render_scale(eta)",
           "f = T * c.G * _connect.render_scale(eta)",
           ("tests/test_random_walk_nee.py::test_sphere_light_and_environment_nee_is_the_same_image_in_expectation",),
           "the random walk's sphere-light NEE without the light's cosine cos_y"),
    Mutant("walk_nee_exclusion_dropped", "render/_random_walk.py",
           "after = after._replace(L=jnp.where(ws.nee, before.L, after.L))", "after = after._replace(L=after.L)",
           ("tests/test_random_walk_nee.py::test_sphere_light_and_environment_nee_is_the_same_image_in_expectation",),
           "paths the walk's NEE counted also count when they reach the light (double counting)"),
    Mutant("pbd_tables_of_air_everywhere", "render/_pbd.py",
           "eta = (ior[:, None] / n_out[None, :]).reshape(-1)  # (nm * nk,)",
           "eta = jnp.repeat(ior / n_out[0], nk)  # (nm * nk,)",
           ("tests/test_render_pbd.py::test_tables_are_the_profile_of_each_outside_index",),
           "every outside index gets the PBD table of air (the miscompiled nested vmap's effect)"),
    Mutant("walk_nested_light_scale_of_glass", "render/_random_walk.py",
           "_connect.render_scale(med.ior[i] / n_light)", "_connect.render_scale(eta)",
           ("tests/test_random_walk_nested.py::test_point_light_through_a_thin_glass_shell",),
           "a point light seen from inside milk in glass scaled by (n_glass / n_milk)^2, not (n_air / n_milk)^2"),
)


def _line_of(text: str, snippet: str) -> int:
    return text[: text.index(snippet)].count("\n") + 1


def locate(m: Mutant, root: str = ROOT) -> int:
    """The line where `m.old` starts; SystemExit (status 2) if it is missing or ambiguous."""
    path = os.path.join(root, m.file)
    with open(path) as f:
        text = f.read()
    n = text.count(m.old)
    if n != 1:
        what = "not found" if n == 0 else f"found {n} times"
        sys.exit(f"mutants.py: {m.name}: snippet {m.old!r} {what} in {m.file}; "
                 "point the snippet at the current source in tests/mutants.py")
    return _line_of(text, m.old)


def _copy_tree(dst: str) -> None:
    ignore = shutil.ignore_patterns(".git", ".venv", "__pycache__", ".pytest_cache", "*.egg-info", ".hypothesis")
    shutil.copytree(ROOT, dst, ignore=ignore, dirs_exist_ok=True)


def run_one(m: Mutant, python: str) -> tuple[str, str, float]:
    """(status, the first failing test or the reason, seconds)."""
    with tempfile.TemporaryDirectory(prefix="glassmilk-mutant-") as tmp:
        _copy_tree(tmp)
        path = os.path.join(tmp, m.file)
        with open(path) as f:
            text = f.read()
        assert text.count(m.old) == 1
        with open(path, "w") as f:
            f.write(text.replace(m.old, m.new))
        env = dict(os.environ, PYTHONPATH=tmp, JAX_PLATFORMS="cpu")
        cmd = [python, "-m", "pytest", "-q", "-x", "-n", "0", "-m", "not slow", "-p", "no:cacheprovider",
               "--no-header", "-rf", *m.tests]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
    out = proc.stdout + proc.stderr
    if proc.returncode == 1:
        failed = [ln.split(" ", 2)[1] for ln in out.splitlines() if ln.startswith("FAILED ")]
        return "killed", (failed[0] if failed else "a test"), dt
    if proc.returncode == 0:
        return "SURVIVED", "-", dt
    tail = " / ".join(out.strip().splitlines()[-3:])
    return f"ERROR (pytest exit {proc.returncode})", tail, dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--check", action="store_true", help="only check that every snippet is found exactly once")
    ap.add_argument("--list", action="store_true", help="list the mutants")
    ap.add_argument("--python", default=sys.executable, help="interpreter that runs pytest")
    args = ap.parse_args(argv)
    by_name = {m.name: m for m in MUTANTS}
    unknown = [n for n in args.names if n not in by_name]
    if unknown:
        sys.exit(f"mutants.py: unknown mutant(s) {', '.join(unknown)}; --list shows them")
    chosen = [by_name[n] for n in args.names] or list(MUTANTS)
    lines = {m.name: locate(m) for m in chosen}  # all snippets checked before anything runs
    if args.list or args.check:
        for m in chosen:
            print(f"{m.name:40s} {m.file}:{lines[m.name]}  {m.what}")
        return 0
    print("| mutant | file:line | what | killed by | status |")
    print("|---|---|---|---|---|")
    bad = 0
    for m in chosen:
        status, by, dt = run_one(m, args.python)
        bad += status != "killed"
        print(f"| {m.name} | {m.file}:{lines[m.name]} | {m.what} | `{by}` | {status} ({dt:.0f} s) |", flush=True)
    print(f"\n{len(chosen) - bad} of {len(chosen)} mutants killed")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
