"""The translucent models' documented error against Mitsuba 3's volumetric path tracer, read
by the tests from README.md itself (tests/_readme.py), so that a stale README fails:

- `DIPOLE_VS_VOLPATH` / `DIFFUSION_VS_VOLPATH`: the accuracy table ("| scene | diffusion
  only: rel. RMSE | mean error | + single scattering: rel. RMSE | mean error | ..."), the
  "+ single scattering" and the "diffusion only" columns, measured by
  `python benchmarks/accuracy.py --spp S --sss-samples N` (the command above the table:
  `ACCURACY_SPP`, `ACCURACY_SSS`);
- `LADDER`: the model ladder ("| scene | model | rel. RMSE (8x8) | mean error | ..."),
  measured by `python benchmarks/ladder.py ...` (`LADDER_SETTINGS`).

Every scene is rendered at 1/8 resolution against the pooled reference in tests/data/;
the numbers include our own Monte Carlo noise at the table's setting and the reference's.
When the model changes, rerun the script and paste its table over the README's.
"""

from __future__ import annotations

from typing import NamedTuple

from _readme import percent, printed_to, table


class ModelError(NamedTuple):
    rel_rmse: float  # relative RMSE of the 8x8 blocks
    mean_error: float  # signed relative mean error
    printed_to: float = 0.0005  # half the last printed digit of both


class Settings(NamedTuple):
    spp: int  # camera samples per pixel of the 1/8-resolution render
    sss_samples: int
    walk_spp: int  # random_walk's spp (ladder)
    scenes: tuple[str, ...]
    models: tuple[str, ...]


def _error(row, rmse_col: int, mean_col: int) -> ModelError:
    return ModelError(percent(row[rmse_col]), percent(row[mean_col]),
                      max(printed_to(row[rmse_col]), printed_to(row[mean_col])))


ACCURACY = table("scene", "diffusion only: rel. RMSE", "mean error", "+ single scattering: rel. RMSE", "mean error")
_flags = ACCURACY.command("accuracy.py")
ACCURACY_SPP = int(_flags.get("--spp", 256))  # benchmarks/accuracy.py's defaults
ACCURACY_SSS = int(_flags.get("--sss-samples", 32))
_d = ACCURACY.column("diffusion only: rel. RMSE")
_s = ACCURACY.column("+ single scattering: rel. RMSE")
DIPOLE_VS_VOLPATH = {row[0]: _error(row, _s, _s + 1) for row in ACCURACY.rows}
DIFFUSION_VS_VOLPATH = {row[0]: _error(row, _d, _d + 1) for row in ACCURACY.rows}
ACCURACY_NOISE = {row[0]: percent(row[ACCURACY.column("reference noise")]) for row in ACCURACY.rows}

# backwards-compatible names: the "+ single scattering" setting and rounding
SPP, SSS_SAMPLES = ACCURACY_SPP, ACCURACY_SSS
PRINTED_TO = 0.0005

LADDER_TABLE = table("scene", "model", "rel. RMSE (8x8)", "mean error")
_lf = LADDER_TABLE.command("ladder.py")
_ladder_rows = LADDER_TABLE.records("scene", "model")
LADDER_SETTINGS = Settings(
    spp=int(_lf.get("--spp", 64)), sss_samples=int(_lf.get("--sss-samples", 16)),
    walk_spp=int(_lf.get("--walk-spp", _lf.get("--spp", 64))),
    scenes=tuple(dict.fromkeys(k[0] for k in _ladder_rows)), models=tuple(dict.fromkeys(k[1] for k in _ladder_rows)))
_lr, _lm = LADDER_TABLE.column("rel. RMSE (8x8)"), LADDER_TABLE.column("mean error")
LADDER = {k: _error(row, _lr, _lm) for k, row in _ladder_rows.items()}
LADDER_NOISE = {k: percent(row[LADDER_TABLE.column("reference noise")]) for k, row in _ladder_rows.items()}
