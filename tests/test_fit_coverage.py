"""Coverage of the fit's standard errors over independent target/fit seeds (slow).

The case of benchmarks/fit_coverage.py: milk_sphere with skim milk at 16x16 px, fit and
target at 16 spp x 32 sss samples x 1 light sample, independent seeds, from whole milk.
A coefficient whose standard error is infinite (reported as undetermined) is counted
apart. With honest standard errors 95.4% of the others would lie within 2 of the truth
and 68.3% within 1. Measured (docs/fitting.md, "Coverage", 24 seeds): 85 +- 3% within 2
against 69 +- 4% for the fixed-key formula; the shortfall is mostly blue, whose sigma_a
and sigma_s come out low in nearly every seed (a bias, not noise), which error bars
cannot cover. The test guards what is reached: over >= 60
determined coefficients (binomial sd <= 5% at 85%; the six of one fit are correlated)
at least 72% within 2, at least 10 points more than the fixed-key formula, and at most
85% within 1 (errors inflated 2x would put ~95% there).
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))


@pytest.mark.slow
def test_standard_errors_cover_the_truth():
    from fit_coverage import coverage_run, rates

    z, z_fixed, rows = coverage_run(20, 16, 16, 32, 16, 32, jacobian_keys=4, log=print)
    ((r1, e1), (r2, e2)), n = rates(z)
    ((f1, _), (f2, _)), nf = rates(z_fixed)
    print(f"reported: {n} determined of {z.size}, |z|<1 {r1:.3f} +- {e1:.3f}, |z|<2 {r2:.3f} +- {e2:.3f}; "
          f"fixed-key formula: |z|<1 {f1:.3f}, |z|<2 {f2:.3f}")
    assert n >= 60, f"only {n} of {z.size} coefficients determined"
    assert r2 >= 0.72, (r2, e2)
    assert r2 >= f2 + 0.10, (r2, f2)
    assert r1 <= 0.85, (r1, e1)
