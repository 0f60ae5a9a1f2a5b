"""`model = "auto"`: per translucent material, the cheapest model whose expected error for
that kind of medium and object is within a tolerance. Plain Python (no JAX): the loader
decides at load time, from the scene file's numbers and geometry, and the choice is part
of the scene's static structure.

The rules are a table of measurements (`ERRORS`, from `python benchmarks/auto_rules.py`,
docs/benchmarks.md "The rules of model = auto"): the mean error of the dipole (with J01
single scattering) and of PBD against the random walk (exact radiative transfer) on grey
spheres lit by a directional light, over a grid of reduced albedos (`ALBEDOS`) and
optical sizes (`SIZES`: sigma_t' x radius, in transport mean free paths), for three kinds
of boundary (`BOUNDARIES`): index-matched (ior 1 in air), in air (ior 1.3) and nested (ior
1.3 inside a glass shell of ior 1.5). A material's expected error for a model is the
largest over its RGB channels of the table's |error|, interpolated bilinearly in
log(1 - albedo') and log(size); beyond the largest size (a plane is infinitely deep) and
above the highest albedo the edge of the table holds (diffusion only gets better there);
below the smallest size or albedo measured a BSSRDF has no expected error and is not
chosen. The random walk is exact (expected error 0) and costs most: the models are tried
in `COST_ORDER` and the first within the tolerance wins.

To update a rule, re-run the benchmark and replace the rows of `ERRORS` (signed percent).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

DEFAULT_TOLERANCE = 3.0
"""Percent: the default of `--sss-tolerance` and `load_scene(..., sss_tolerance=)`."""

COST_ORDER = ("dipole", "pbd", "random_walk")
"""Cheapest first. Measured on the ladder's scenes (docs/benchmarks.md "The model ladder":
dipole + single scattering 1.1-2.2 s, PBD 1.4-2.3 s, random walk 8-32 s at 1/8
resolution): the dipole and PBD cost about the same, the random walk 4-30x that. The
dipole comes first (the default model, and the one the fitter was tested with)."""

BOUNDARIES = ("matched", "air", "nested")
"""matched: the medium's ior within `MATCHED_IOR` of 1 and not inside another medium;
air: any other ior, in air; nested: the solid overlaps a dielectric or another
translucent solid (milk in a glass), where the boundary's relative index is not the
medium's own ior."""
MATCHED_IOR = 0.05

ALBEDOS = (0.5, 0.8, 0.95, 0.99, 0.999)
"""Reduced albedos sigma_s' / sigma_t' of the table's rows."""
SIZES = (1.0, 3.0, 10.0, 30.0, 100.0)
"""Optical sizes sigma_t' x radius (transport mean free paths) of the table's columns."""

# ERRORS[boundary][model][row][column]: the mean error in percent of the model's image
# against the random walk's, rows over ALBEDOS, columns over SIZES, as measured by
# `python benchmarks/auto_rules.py --boundaries matched,air` (directional light; standard
# errors 0.5-1.1 %) and `... --boundaries nested --light sphere` (a sphere light, which
# the random walk finds by its paths: its next-event estimation through a surrounding
# glass is not trusted here; standard errors 3-10 %); 12x12, BSSRDFs 16 spp x 16 sss
# samples, random walk 64 spp, two keys each; the table in docs/benchmarks.md. The nested
# rows were measured in a thin glass shell (radius 1.1 x the medium's).
ERRORS: dict[str, dict[str, tuple[tuple[float, ...], ...]]] = {
    "matched": {
        "dipole": (
            (20.7, 27.0, 29.7, 31.4, 33.5),
            (16.5, 18.6, 19.1, 21.2, 22.8),
            (17.9, 20.0, 16.9, 17.5, 18.7),
            (20.3, 25.9, 17.9, 15.5, 17.2),
            (21.2, 29.0, 21.3, 16.8, 16.7),
        ),
        "pbd": (
            (-18.7, -14.4, -9.6, -7.1, -5.1),
            (-8.6, -6.8, -3.8, -1.1, 0.6),
            (2.1, 2.4, 1.9, 3.4, 4.6),
            (7.4, 10.1, 5.3, 4.3, 6.0),
            (9.0, 13.3, 9.4, 6.5, 6.8),
        ),
    },
    "air": {
        "dipole": (
            (-2.2, 32.7, 53.4, 60.3, 63.7),
            (-15.0, 4.9, 19.9, 26.1, 29.3),
            (-22.3, -10.0, -0.8, 3.8, 7.5),
            (-23.1, -11.0, -5.6, -3.2, 0.5),
            (-22.7, -8.9, -2.9, -2.7, -0.6),
        ),
        "pbd": (
            (-41.4, -20.2, -4.8, 0.4, 3.0),
            (-40.0, -22.8, -8.0, -2.3, 0.6),
            (-37.2, -22.0, -8.6, -3.1, 0.5),
            (-34.7, -16.9, -6.9, -3.1, 0.5),
            (-33.2, -13.7, -2.9, -1.4, 1.0),
        ),
    },
    "nested": {
        "dipole": (
            (-4.0, 36.3, 42.4, 45.2, 46.6),
            (-4.8, 21.8, 36.6, 45.6, 42.2),
            (-4.1, 21.7, 27.3, 31.2, 32.7),
            (-4.1, 23.1, 20.0, 24.0, 23.7),
            (-3.2, 26.5, 22.8, 20.6, 19.4),
        ),
        "pbd": (
            (6.6, 44.5, 53.3, 57.7, 59.9),
            (9.2, 30.3, 47.0, 57.8, 54.7),
            (13.4, 34.4, 44.8, 50.1, 52.5),
            (16.5, 41.4, 45.9, 53.7, 54.3),
            (17.6, 48.2, 55.7, 58.7, 59.2),
        ),
    },
}


@dataclasses.dataclass(frozen=True)
class ModelChoice:
    """What `model = "auto"` chose for one translucent material, and why.

    `albedo` and `size` are the hardest channel's reduced albedo and the smallest optical
    size (sigma_t' x the smallest extent of the material's solids, in transport mean free
    paths; inf for a plane or a material no shape uses); `expected` holds (model,
    expected error in percent or None where the table has no measurement) for every
    model considered; `note` says why a model was left out (the random walk with
    transport "path", a BSSRDF without its measured setting)."""

    material: str
    model: str
    tolerance: float
    albedo: float
    size: float
    boundary: str
    expected: tuple[tuple[str, float | None], ...]
    note: str = ""
    # what the rule was given besides the coefficients, so that `rechoose` can apply it
    # to other coefficients (a fit's): the smallest extent of the material's solids
    # (scene units), its mm per unit and ior, why the random walk was not available
    extent: float = math.inf
    mm_per_unit: float = 1.0
    ior: float = 1.0
    unavailable: str = ""
    single_scattering: bool = True

    def rechoose(self, sigma_a, sigma_s, g=0.0, tolerance: float | None = None) -> "ModelChoice":
        """The choice the same rule makes for other coefficients of this material (1/mm
        per RGB), on the same solids and boundary, at this tolerance or another one."""
        return choose(self.material, sigma_a, sigma_s, g, self.ior, self.mm_per_unit, [self.extent],
                      self.boundary == "nested", self.tolerance if tolerance is None else tolerance,
                      random_walk=self.unavailable, single_scattering=self.single_scattering)

    def error(self, model: str) -> float | None:
        return dict(self.expected).get(model)

    def reason(self) -> str:
        size = "semi-infinite" if math.isinf(self.size) else f"{self.size:.3g} mfp deep"
        where = {"matched": "index-matched", "air": "in air", "nested": "inside another medium"}[self.boundary]
        head = f"reduced albedo {self.albedo:.4g}, {size}, {where}"
        err = self.error(self.model)
        if self.model == "random_walk":
            shown = ", ".join(f"{m} {'unmeasured' if e is None else f'{e:.1f} %'}"
                              for m, e in self.expected if m != "random_walk")
            why = f"expected error {shown}: none within {self.tolerance:g} %" if shown else "exact"
        elif err is not None and err <= self.tolerance:
            why = f"expected error {err:.1f} % <= {self.tolerance:g} %"
        else:  # the best a BSSRDF can do where the random walk is not available
            why = f"expected error {'unmeasured' if err is None else f'{err:.1f} %'} > {self.tolerance:g} %, the least of the models available"
        return f"{head}: {why}" + (f"; {self.note}" if self.note else "")

    def line(self) -> str:
        """One line for the command line: ``milk: dipole (reduced albedo 0.9963, ...)``."""
        return f"{self.material}: {self.model} ({self.reason()})"


def _interp(table, albedo: float, size: float) -> float | None:
    """|error| (percent) at (albedo, size), bilinear in log(1 - albedo) and log(size);
    None below the smallest albedo or size measured."""
    if albedo < ALBEDOS[0] - 1e-12 or size < SIZES[0] - 1e-12:
        return None
    u_grid = [-math.log(1 - a) for a in ALBEDOS]
    v_grid = [math.log(s) for s in SIZES]
    u = -math.log(max(1 - min(albedo, ALBEDOS[-1]), 1e-300))
    v = math.log(min(size, SIZES[-1]))
    i = min(max(int(np.searchsorted(u_grid, u, side="right")) - 1, 0), len(u_grid) - 2)
    j = min(max(int(np.searchsorted(v_grid, v, side="right")) - 1, 0), len(v_grid) - 2)
    s = min(max((u - u_grid[i]) / (u_grid[i + 1] - u_grid[i]), 0.0), 1.0)
    t = min(max((v - v_grid[j]) / (v_grid[j + 1] - v_grid[j]), 0.0), 1.0)
    e = [[abs(table[i + a][j + b]) for b in (0, 1)] for a in (0, 1)]
    return (1 - s) * ((1 - t) * e[0][0] + t * e[0][1]) + s * ((1 - t) * e[1][0] + t * e[1][1])


def expected_error(model: str, boundary: str, albedo, size) -> float | None:
    """The expected |mean error| in percent of `model` against exact transport for a
    medium of reduced albedo `albedo` and optical size `size` (per channel: arrays or
    numbers; the largest over channels), behind a boundary of kind `boundary`; 0 for
    the random walk, None where the table has no measurement."""
    if model == "random_walk":
        return 0.0
    table = ERRORS.get(boundary, {}).get(model)
    if table is None:
        return None
    worst = 0.0
    for a, s in zip(np.atleast_1d(np.asarray(albedo, float)), np.atleast_1d(np.asarray(size, float))):
        e = _interp(table, float(a), float(s))
        if e is None:
            return None
        worst = max(worst, e)
    return worst


def reduced(sigma_a, sigma_s, g):
    """(reduced albedo, sigma_t') per channel."""
    sa, ss, g = (np.broadcast_to(np.asarray(x, float), (3,)) for x in (sigma_a, sigma_s, g))
    ssp = ss * (1 - g)
    st = sa + ssp
    with np.errstate(invalid="ignore", divide="ignore"):
        albedo = np.where(st > 0, ssp / np.where(st > 0, st, 1), 0.0)
    return albedo, st


def choose(material: str, sigma_a, sigma_s, g, ior: float, mm_per_unit: float, extents, nested: bool,
           tolerance: float, *, random_walk: str = "", single_scattering: bool = True) -> ModelChoice:
    """The model `auto` picks for one material: its coefficients (1/mm per RGB), ior,
    mm per scene unit, the smallest extent of each of its solids (scene units; inf for a
    plane), whether some solid of it is nested in another medium, and the tolerance
    (percent). `random_walk`: why the random walk is not available here ("" if it is);
    `single_scattering`: the material's flag (the table measured the dipole with it)."""
    albedo, st = reduced(sigma_a, sigma_s, g)
    smallest = min((float(e) for e in extents), default=math.inf)
    size = st * smallest * float(mm_per_unit)
    if nested:
        boundary = "nested"
    else:
        boundary = "matched" if abs(float(ior) - 1.0) <= MATCHED_IOR else "air"
    notes = []
    expected = []
    candidates = []
    for model in COST_ORDER:
        if model == "dipole" and not single_scattering:
            notes.append("dipole not considered: single_scattering = false (the table measured the dipole with it)")
            continue
        if model == "random_walk" and random_walk:
            notes.append(f"random walk not available: {random_walk}")
            continue
        if model != "random_walk" and boundary not in ERRORS:
            expected.append((model, None))
            continue
        expected.append((model, expected_error(model, boundary, albedo, size)))
        candidates.append(model)
    errors = dict(expected)
    chosen = next((m for m in candidates if errors[m] is not None and errors[m] <= tolerance), None)
    if chosen is None:  # nothing within the tolerance and no random walk: the least error measured
        measured = [m for m in candidates if errors[m] is not None]
        chosen = min(measured, key=lambda m: errors[m]) if measured else candidates[0] if candidates else "dipole"
    return ModelChoice(material, chosen, float(tolerance), float(np.min(albedo)), float(np.min(size)), boundary,
                       tuple(expected), "; ".join(notes), smallest, float(mm_per_unit), float(ior), random_walk,
                       bool(single_scattering))
