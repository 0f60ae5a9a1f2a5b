"""The fitted materials as TOML tables to paste into a scene file (docs/scenes.md)."""

from __future__ import annotations

import os

import numpy as np

from ._result import FitResult, MaterialFit


def _num(x, dtype: str = "float64") -> str:
    """A float as TOML: the shortest decimal that reads back to the same value in the
    scene's dtype (1.3, not 1.2999999523162842, for a float32 scene)."""
    if dtype == "float32":  # explicit: str() of a numpy scalar follows the print options
        v = np.float32(x)
        if v != 0 and not 1e-5 <= abs(v) < 1e16:
            return np.format_float_scientific(v, unique=True, trim="0")
        return np.format_float_positional(v, unique=True, trim="0")
    return repr(float(x))


def _rgb(v, dtype) -> str:
    v = np.asarray(v, np.float64).reshape(-1)
    if np.all(v == v[0]):
        return _num(v[0], dtype)
    return "[" + ", ".join(_num(x, dtype) for x in v) + "]"


def material_table(m: MaterialFit) -> str:
    """``[materials.NAME]`` with type, sigma_a, sigma_s (RGB, 1/mm, unreduced), g, ior,
    the model the coefficients were fitted with (coefficients are the model's: a dipole
    fit is not a measurement of the medium), and mm_per_unit / single_scattering where they differ from the scene defaults (1.0,
    true). The standard errors go in a comment above the table."""
    lines = [
        f"# {m.name}: standard errors sigma_a +- [{', '.join(f'{e:.3g}' for e in m.sigma_a_err)}], "
        f"sigma_s +- [{', '.join(f'{e:.3g}' for e in m.sigma_s_err)}] (1/mm)",
        f"# reduced scattering sigma_s' = sigma_s (1 - g) = [{', '.join(f'{x:.6g}' for x in m.sigma_s_prime)}] (1/mm)",
        f"[materials.{m.name}]",
        'type = "translucent"',
        f"sigma_a = [{', '.join(_num(x, m.dtype) for x in m.sigma_a)}]",
        f"sigma_s = [{', '.join(_num(x, m.dtype) for x in m.sigma_s)}]",
        f"g = {_rgb(m.g, m.dtype)}",
        f"ior = {_num(m.ior, m.dtype)}",
        f'model = "{m.model}"',
    ]
    if m.mm_per_unit != 1.0:
        lines.append(f"mm_per_unit = {_num(m.mm_per_unit, m.dtype)}")
    if not m.single_scattering:
        lines.append("single_scattering = false")
    return "\n".join(lines) + "\n"


def fitted_toml(result: FitResult, *, source: str | None = None) -> str:
    """The whole fitted file: a header comment and one table per fitted material."""
    head = [
        "# Translucent materials fitted by glassmilk fit; paste the tables into a scene file.",
        "# sigma_a, sigma_s in 1/mm (sigma_s unreduced; g and ior as in the scene, not fitted).",
        f"# solver {result.solver}, {result.num_steps} steps, "
        + ("converged" if result.success else f"NOT converged ({result.result})")
        + f", relative RMSE {', '.join(f'{r:.4f}' for r in result.rel_rmse)}",
    ]
    if source:
        head.append(f"# scene: {source}")
    if result.stages:
        head.append("# solves (model, resolution, samples, steps, loss, time): " + "; ".join(
            f"{st.model or '?'} {st.width}x{st.height} {st.spp}x{st.sss_samples} {st.num_steps} steps "
            f"{st.loss:.5g} {st.time_s:.1f} s" for st in result.stages))
    for k, r in enumerate(result.ladder if len(result.ladder) > 1 else ()):
        for m in r.materials.values():
            head.append(f"# rung {k} ({r.model}): {m.name} sigma_a = [{', '.join(f'{x:.6g}' for x in m.sigma_a)}] "
                        f"+- [{', '.join(f'{x:.3g}' for x in m.sigma_a_err)}], sigma_s = "
                        f"[{', '.join(f'{x:.6g}' for x in m.sigma_s)}] +- [{', '.join(f'{x:.3g}' for x in m.sigma_s_err)}]"
                        f", loss {r.loss_history[-1]:.5g}, {r.num_steps} steps, {r.time_s:.1f} s")
    if result.exposure is not None:
        head.append(f"# fitted exposure per target: [{', '.join(f'{e:.6g}' for e in result.exposure)}]")
    for line in getattr(result, "nuisance_lines", ()):
        head.append(f"# {line}")
    return "\n".join(head) + "\n\n" + "\n".join(material_table(m) for m in result.materials.values())


def write_fitted_toml(path, result: FitResult, *, source: str | None = None) -> None:
    """Write `fitted_toml(result)` to `path` (atomically: a temporary file, then a rename)."""
    path = os.fspath(path)
    text = fitted_toml(result, source=source)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)
