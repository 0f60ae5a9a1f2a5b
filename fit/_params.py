"""The unknowns of a fit and how they enter the scene.

Unknowns are unconstrained: log sigma_a and log sigma_s (1/mm) per RGB channel of every
fitted material, and optionally one log exposure per target. They live in a dict of
arrays, the `params` pytree the solvers iterate on:

    {"log_sigma_a": (M, 3), "log_sigma_s": (M, 3), "log_exposure": (T,)}

with M fitted materials (in the order given) and T targets ("log_exposure" only when
exposures are fitted). `g`, `ior` and `mm_per_unit` stay as in the scene.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

import dipole
from render import Scene

from ._errors import FitError

SIGMA_FLOOR = 1e-6
"""Smallest coefficient [1/mm] an initial guess is raised to before taking its log
(sigma_a = 0 would give log = -inf; formula sheet sec. 5)."""


def check_materials(scene: Scene, materials) -> tuple[str, ...]:
    """The names in `materials` as a tuple, after checking that each names a translucent
    material of `scene`. Raises `FitError` naming the scene file otherwise."""
    if isinstance(materials, str):
        materials = (materials,)
    materials = tuple(materials)
    if not materials:
        raise FitError("no material to fit: name at least one translucent material (--material NAME)")
    infos = {m.name: m for m in scene.structure.materials}
    translucent = [m.name for m in scene.structure.materials if m.mtype == "translucent"]
    for name in materials:
        if not isinstance(name, str):
            raise FitError(f"material names must be strings, got {name!r}")
        if name not in infos:
            import difflib

            near = difflib.get_close_matches(name, list(infos), n=1, cutoff=0.5)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise FitError(f"{scene.source}: unknown material {name!r}{hint}; the scene's translucent "
                           f"materials are: {', '.join(translucent) or '(none)'}")
        if infos[name].mtype != "translucent":
            raise FitError(f"{scene.source}: material {name!r} is {infos[name].mtype}, not translucent; only "
                           f"translucent materials have sigma_a and sigma_s to fit (translucent: "
                           f"{', '.join(translucent) or '(none)'})")
    dup = sorted({n for n in materials if materials.count(n) > 1})
    if dup:
        raise FitError(f"material {dup[0]!r} is named more than once")
    return materials


def _initial_values(scene: Scene, name: str, init) -> tuple[np.ndarray, np.ndarray]:
    """(sigma_a, sigma_s) to start from for material `name`: the scene's values, a
    preset name (its sigma_s' is kept with the scene's g), or a mapping with sigma_a
    and/or sigma_s (numbers or 3 numbers, 1/mm)."""
    p = scene.material_params(name)
    sa, ss = np.asarray(p["sigma_a"], np.float64), np.asarray(p["sigma_s"], np.float64)
    if init is None:
        return sa, ss
    if isinstance(init, str):
        try:
            pre = dipole.preset(init)
        except ValueError as e:
            raise FitError(f"initial guess for {name!r}: {e}") from None
        g = np.asarray(p["g"], np.float64)
        # keep the preset's reduced coefficient sigma_s' = sigma_s (1 - g) with the scene's g
        return np.asarray(pre.sigma_a, np.float64), np.asarray(pre.sigma_s * (1 - pre.g), np.float64) / (1 - g)
    if isinstance(init, Mapping):
        extra = set(init) - {"sigma_a", "sigma_s"}
        if extra:
            raise FitError(f"initial guess for {name!r}: unknown keys {sorted(extra)} (expected sigma_a, sigma_s)")
        out = []
        for key, default in (("sigma_a", sa), ("sigma_s", ss)):
            v = np.asarray(init.get(key, default), np.float64) * np.ones(3)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise FitError(f"initial guess for {name!r}: {key} must be a number or 3 numbers >= 0, got {init[key]!r}")
            out.append(v)
        return out[0], out[1]
    raise FitError(f"initial guess for {name!r} must be a preset name or a mapping with sigma_a/sigma_s, got {init!r}")


def initial_params(scene: Scene, materials: Sequence[str], n_targets: int, fit_exposure: bool, init=None) -> dict:
    """The starting `params` pytree (see the module docstring), in JAX's default float
    (float64 when x64 is enabled, whatever the scene's dtype: optimistix's damped
    operators take the default float, and `with_material` casts back to the scene).
    `init` is None (start from the scene), a preset name for every material, or a
    mapping material name -> preset name or {"sigma_a": ..., "sigma_s": ...}."""
    if init is not None and not isinstance(init, (str, Mapping)):
        raise FitError(f"init must be a preset name or a mapping material name -> initial guess, got {init!r}")
    if isinstance(init, Mapping):
        unknown = sorted(set(init) - set(materials))
        if unknown:
            raise FitError(f"init names materials that are not fitted: {unknown} (fitted: {list(materials)})")
    la, ls = [], []
    for name in materials:
        guess = init.get(name) if isinstance(init, Mapping) else init
        sa, ss = _initial_values(scene, name, guess)
        la.append(np.log(np.maximum(sa, SIGMA_FLOOR)))
        ls.append(np.log(np.maximum(ss, SIGMA_FLOOR)))
    dt = jnp.result_type(float)
    params = {"log_sigma_a": jnp.asarray(np.stack(la), dt), "log_sigma_s": jnp.asarray(np.stack(ls), dt)}
    if fit_exposure:
        params["log_exposure"] = jnp.zeros((n_targets,), dt)
    return params


def apply_params(scene: Scene, params: dict, materials: Sequence[str]) -> Scene:
    """`scene` with the fitted materials' sigma_a, sigma_s set from `params` (traceable:
    only array leaves change, nothing recompiles)."""
    for i, name in enumerate(materials):
        scene = scene.with_material(name, sigma_a=jnp.exp(params["log_sigma_a"][i]),
                                    sigma_s=jnp.exp(params["log_sigma_s"][i]))
    return scene


def param_names(materials: Sequence[str], n_exposures: int) -> list[str]:
    """Names of the entries of the flattened `params` vector, in `ravel_pytree` order
    (dict keys sorted: log_exposure, log_sigma_a, log_sigma_s)."""
    names = [f"log_exposure[{t}]" for t in range(n_exposures)]
    for key in ("sigma_a", "sigma_s"):
        names += [f"log_{key}[{m}][{c}]" for m in materials for c in "RGB"]
    return names
