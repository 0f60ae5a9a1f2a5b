"""Coverage of the fit's standard errors over independent target/fit seeds (slow).

The case of benchmarks/fit_coverage.py: milk_sphere with skim milk at 16x16 px, fit and
target at 16 spp x 32 sss samples x 1 light sample, independent seeds, from whole milk.
A coefficient whose standard error is infinite (reported as undetermined) is counted
apart. z is taken in the covariance's own space, the log-parameters:
(log fitted - log true) / SE(log sigma). With honest standard errors 95.4% of the
others lie within 2 of the truth and 68.3% within 1; over n = 120 coefficients (20 seeds x 6) the binomial
standard deviation of the observed rates is sqrt(p (1 - p) / n) = 1.9% and 4.2%. The
test asserts at least 95.4% - 3 x 1.9% = 89.7% within 2, and within 1 at least
68.3% - 3 x 4.2% = 55.5% (errors not too small) and at most 86.6%, the rate if the
errors were 1.5x too large (measured over these seeds: 78%, the errors are somewhat
conservative, docs/fitting.md "Coverage"). The six coefficients of one fit are
correlated, so the true spread of the rates is somewhat wider than the binomial one: 3
standard deviations, not 2. And no bias: for each coefficient the mean of z over the
seeds, whose standard deviation is 1 / sqrt(seeds) for honest errors, lies within 3.5 of
those of 0 (the fixed-key minimum had blue's sigma_a at a mean z near -2: the
render's variance in its loss, docs/fitting.md "Coverage").
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))

P1, P2 = 0.683, 0.954  # Gaussian: within 1 and within 2 standard errors
P_INFLATED = 0.866  # within 1 of errors 1.5x too large: P(|z| < 1.5)


@pytest.mark.slow
def test_standard_errors_cover_the_truth():
    from fit_coverage import coverage_run, rates, z_scores

    rows = coverage_run(20, 16, 16, 32, 16, 32, jacobian_keys=4, log=print)[2]
    zs = z_scores(rows)["log"]
    z = zs["reported"]
    ((r1, e1), (r2, e2)), n = rates(z)
    ((p1, _), (p2, _)), _ = rates(zs["fixed_key"])
    ((f1, _), (f2, _)), _ = rates(zs["formula"])
    print(f"reported: {n} determined of {z.size}, |z|<1 {r1:.3f} +- {e1:.3f}, |z|<2 {r2:.3f} +- {e2:.3f}; "
          f"fixed-key value with its sandwich: |z|<1 {p1:.3f}, |z|<2 {p2:.3f}; fixed-key formula: |z|<1 {f1:.3f}, "
          f"|z|<2 {f2:.3f}")
    assert n >= 100, f"only {n} of {z.size} coefficients determined"
    sd1, sd2 = np.sqrt(P1 * (1 - P1) / n), np.sqrt(P2 * (1 - P2) / n)
    assert r2 >= P2 - 3 * sd2, (r2, P2 - 3 * sd2)
    assert P1 - 3 * sd1 <= r1 <= P_INFLATED, (r1, P1 - 3 * sd1, P_INFLATED)
    mean_z = np.where(np.isfinite(z), z, 0).mean(axis=0)
    assert np.all(np.abs(mean_z) <= 3.5 / np.sqrt(z.shape[0])), (np.round(mean_z, 2), 3.5 / np.sqrt(z.shape[0]))
