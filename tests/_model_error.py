"""The dipole's documented model error against Mitsuba 3's volumetric path tracer, read by
the tests from this one table: the README's accuracy table, "+ single scattering"
columns (relative RMSE and relative mean error of 8x8-pooled images, whole image).

Those numbers come from `python benchmarks/accuracy.py --spp 128 --sss-samples 32`
(every scene at 1/8 resolution against the pooled reference in tests/data/), so they
include our own Monte Carlo noise at that setting and the reference's. When the model
changes, rerun the script and update the README table and this one together.
"""

from __future__ import annotations

from typing import NamedTuple


class ModelError(NamedTuple):
    rel_rmse: float  # relative RMSE of the 8x8 blocks (the README prints it to 0.1%)
    mean_error: float  # signed relative mean error (to 0.1%)


# The settings the numbers were measured at (camera samples per pixel of the 1/8
# resolution render and BSSRDF samples per hit).
SPP = 128
SSS_SAMPLES = 32
PRINTED_TO = 0.0005  # half the last printed digit (0.1%)

DIPOLE_VS_VOLPATH = {
    "milk_sphere": ModelError(0.058, -0.020),
    "skim_vs_whole": ModelError(0.089, -0.029),
    "marble_scales": ModelError(0.197, -0.058),
    "milk_in_glass_sphere": ModelError(0.131, -0.012),
    "glass_of_milk": ModelError(0.209, -0.135),
}
