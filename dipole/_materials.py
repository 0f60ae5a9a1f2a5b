"""Measured scattering presets (Jensen et al. 2001; Narasimhan et al. 2006), in 1/mm.

Loaded at import, in plain Python, from ``dipole/data/materials.toml`` (a copy of the
project's reference table; every number there cites its source file). Look presets up
by name before tracing starts.

- ``jensen2001.*`` rows (J01, table of measured parameters, via pbrt-v3
  ``src/core/medium.cpp`` SubsurfaceParameterTable; eta from Mitsuba 0.6): Jensen's table
  gives the REDUCED sigma_s' only. We store sigma_s = sigma_s' with g = 0, which leaves
  the dipole unchanged (it only needs sigma_s') but makes single scattering isotropic.
- ``narasimhan2006.*`` rows (Narasimhan et al. 2006, via Mitsuba 0.6
  ``src/medium/materials.h``): the unreduced sigma_s and g are stored as given.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np
from jaxtyping import Float

from ._table import ALBEDO_THRESHOLD as ALBEDO_THRESHOLD, preset_table


class UnknownPresetError(ValueError):
    """Raised by `preset` for a name that is not in the table (a ValueError, not KeyError)."""


class Preset(eqx.Module):
    """One measured material: array leaves and static descriptive fields.

    **Fields:**

    - `sigma_a`: absorption coefficient, shape (3,) RGB [1/mm].
    - `sigma_s`: unreduced scattering coefficient, shape (3,) [1/mm]. For Jensen rows it is
      Jensen's sigma_s' (with `g` = 0), see the module docstring.
    - `g`: Henyey-Greenstein mean cosine, shape (3,) [-].
    - `eta`: relative index n_material / n_outside used with the data, shape () [-].
    - `name`: the TOML key (e.g. ``"wholemilk"``); `label`: the display name.
    - `table`: ``"jensen2001"`` or ``"narasimhan2006"``; `source`: where the numbers come from.
    - `notes`: the TOML notes (caveats, validity).
    - `dipole_valid`: False when the reduced albedo of some channel is below
      `ALBEDO_THRESHOLD` = 0.95 (sigma_a not << sigma_s'): the diffusion dipole is
      inaccurate there; prefer single scattering / volumetric path tracing.

    Leaves are float64 numpy arrays; JAX converts them to its default float on use.
    """

    sigma_a: Float[np.ndarray, "3"]
    sigma_s: Float[np.ndarray, "3"]
    g: Float[np.ndarray, "3"]
    eta: Float[np.ndarray, ""]
    name: str = eqx.field(static=True)
    label: str = eqx.field(static=True)
    table: str = eqx.field(static=True)
    source: str = eqx.field(static=True)
    notes: tuple[str, ...] = eqx.field(static=True)
    dipole_valid: bool = eqx.field(static=True)

    def __check_init__(self):
        for field in ("sigma_a", "sigma_s", "g"):
            if np.shape(getattr(self, field)) != (3,):
                raise ValueError(f"Preset {self.name!r}: {field} must have shape (3,) (RGB).")
        if np.shape(self.eta) != ():
            raise ValueError(f"Preset {self.name!r}: eta must be a scalar.")


def _load() -> dict[str, Preset]:
    return {key: Preset(**row.fields()) for key, row in preset_table().items()}


presets: dict[str, Preset] = _load()
"""All presets of both tables, name (TOML key) -> `Preset`. Treat as read-only."""


def preset(name: str) -> Preset:
    """Look up a measured preset by its TOML key (e.g. ``"wholemilk"``, ``"regular_milk"``).

    **Arguments:**

    - `name`: the preset name (plain Python string, before tracing).

    **Returns:** the `Preset` (sigma_a, sigma_s in 1/mm; g, eta dimensionless).

    **Raises:** `UnknownPresetError` (a `ValueError`) naming the closest valid names.
    """
    try:
        return presets[name]
    except (KeyError, TypeError):
        import difflib

        close = difflib.get_close_matches(str(name), presets, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise UnknownPresetError(
            f"Unknown material preset {name!r}.{hint} Valid names: {', '.join(sorted(presets))}."
        ) from None


def validity_notes(name: str) -> tuple[str, ...]:
    """The caveats recorded for a preset, including when the dipole is inaccurate.

    Returns the TOML notes; if the reduced albedo is below `ALBEDO_THRESHOLD` and the
    table carries no note saying so, a generated one is appended.

    **Arguments:** `name`: the preset name.

    **Returns:** a tuple of human-readable notes (possibly empty).
    """
    p = preset(name)
    notes = p.notes
    if not p.dipole_valid and not any("dipole is inaccurate" in n for n in notes):
        notes = notes + (
            f"reduced albedo < {ALBEDO_THRESHOLD}: the diffusion dipole is inaccurate here",
        )
    return notes
