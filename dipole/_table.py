"""The measured preset table (``dipole/data/materials.toml``) read in plain Python and
NumPy, without JAX: the scene loader validates preset names and values with it before
JAX starts, and ``glassmilk presets`` prints it. `dipole.presets` holds the same rows
as `dipole.Preset` modules."""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import tomllib

import numpy as np

TABLES = ("jensen2001", "narasimhan2006")

ALBEDO_THRESHOLD = 0.95
"""Minimum reduced albedo alpha' below which the diffusion dipole is flagged inaccurate."""


@dataclasses.dataclass(frozen=True)
class PresetRow:
    """One row of the table, with the fields of `dipole.Preset` (sigma_a, sigma_s in
    1/mm, unreduced; g and eta dimensionless; float64 read-only arrays)."""

    sigma_a: np.ndarray
    sigma_s: np.ndarray
    g: np.ndarray
    eta: np.ndarray
    name: str
    label: str
    table: str
    source: str
    notes: tuple[str, ...]
    dipole_valid: bool

    def fields(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def _frozen(values) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    array.flags.writeable = False
    return array


def preset_units() -> dict:
    """The table's [units] section (e.g. ``{"sigma": "mm^-1", "channels": [...]}``)."""
    return dict(_data().get("units", {}))


@functools.cache
def _data() -> dict:
    text = importlib.resources.files(__package__).joinpath("data", "materials.toml").read_text()
    return tomllib.loads(text)


@functools.cache
def preset_table() -> dict[str, PresetRow]:
    """All presets of both tables, name (TOML key) -> `PresetRow`, in table order.
    Jensen 2001 rows give the reduced sigma_s' only: stored as sigma_s with g = 0."""
    data = _data()
    rows: dict[str, PresetRow] = {}
    for table in TABLES:
        for key, row in data[table].items():
            if key in rows:
                raise ValueError(f"materials.toml: preset name {key!r} appears twice.")
            sigma_a = _frozen(row["sigma_a"])
            if table == "jensen2001":
                sigma_s = _frozen(row["sigma_s_prime"])  # Jensen's table gives sigma_s'.
                g = _frozen(np.zeros(3))
            else:
                sigma_s = _frozen(row["sigma_s"])
                g = _frozen(row["g"])
            sigma_s_prime = sigma_s * (1 - g)
            alpha_prime = sigma_s_prime / (sigma_s_prime + sigma_a)
            rows[key] = PresetRow(
                sigma_a=sigma_a, sigma_s=sigma_s, g=g, eta=_frozen(row["eta"]), name=key, label=row["name"],
                table=table, source=row["source"], notes=tuple(row.get("notes", ())),
                dipole_valid=bool(np.min(alpha_prime) >= ALBEDO_THRESHOLD),
            )
    return rows
