"""README.md's example fit (`python examples/fit_milk.py`): its table ("| 1/mm | true |
fitted +- standard error | z |") and the sentence "Every coefficient is within X standard
errors of the truth", read from README.md by the table's header.

In the default run: the "true" column is the skim milk preset and the z column is
(fitted - true) / standard error of the printed numbers, within X. Slow: the example run
at its own settings reproduces the printed fit (a deterministic configuration: fixed
seeds) to within the printed digit plus 0.2 standard errors, the distance the fit's
stopping rule leaves open (a solve stops when a step can no longer move the solution by
more than 0.2 standard errors), and its standard errors to the printed digit plus 20 %."""

from __future__ import annotations

import importlib.util
import os
import re
import sys

import numpy as np
import pytest

import dipole
from _readme import README, printed_to, table

EXAMPLES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples")


def _numbers(cell: str) -> list[str]:
    return [x.strip() for x in cell.split(",")]


def example_table():
    """{"sigma_a": (true, fitted, se, z), "sigma_s": ...}, each a list of printed strings
    per channel R, G, B, and X of "within X standard errors"."""
    t = table("1/mm", "true", "fitted +- standard error", "z")
    out = {}
    for row in t.rows:
        key = row[0].split()[0]
        true = _numbers(row[t.column("true")])
        pairs = [re.fullmatch(r"([\d.]+)\s*\+-\s*([\d.]+)", c) for c in _numbers(row[t.column("fitted +- standard error")])]
        assert all(pairs), f"README.md: example fit table: {row} is not 'VALUE +- SE, ...'"
        z = _numbers(row[t.column("z")])
        out[key] = (true, [m.group(1) for m in pairs], [m.group(2) for m in pairs], z)
    with open(README, encoding="utf-8") as f:
        m = re.search(r"Every coefficient is within ([\d.]+) standard errors of the truth", f.read())
    assert m, "README.md: the sentence 'Every coefficient is within X standard errors of the truth' is not found"
    return out, float(m.group(1))


def test_example_table_is_consistent():
    """The printed table agrees with itself and with the preset: true = skim milk, z =
    (fitted - true) / SE to the printed digits, and every |z| within the sentence's X."""
    rows, within = example_table()
    skim = dipole.presets["skimmilk"]
    assert set(rows) == {"sigma_a", "sigma_s"}
    for key, truth in (("sigma_a", skim.sigma_a), ("sigma_s", skim.sigma_s)):
        true, fitted, se, z = rows[key]
        for c in range(3):
            assert abs(float(true[c]) - float(truth[c])) <= printed_to(true[c]) + 1e-12, (key, c)
            f, e = float(fitted[c]), float(se[c])
            # z from the printed (rounded) numbers: the rounding of fitted and SE bounds it
            df, de = printed_to(fitted[c]), printed_to(se[c])
            corners = [(f + sf * df - float(truth[c])) / (e + se_ * de) for sf in (-1, 1) for se_ in (-1, 1)]
            zz = float(z[c])
            assert min(corners) - printed_to(z[c]) <= zz <= max(corners) + printed_to(z[c]), (key, c, zz, corners)
            assert abs(zz) <= within, (key, c, zz, within)


def _load_example(name):
    if EXAMPLES not in sys.path:
        sys.path.insert(0, EXAMPLES)
    spec = importlib.util.spec_from_file_location(f"example_{name}", os.path.join(EXAMPLES, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_example_fit_reproduces_the_readme_table(tmp_path):
    """`python examples/fit_milk.py` at its own settings (32x32, 16 spp x 32 BSSRDF
    samples, target at 64 spp with another seed) against the README's table."""
    rows, within = example_table()
    out = _load_example("fit_milk").main(["--out", str(tmp_path)])
    m = out["result"].materials["milk"]
    sa_true, ss_true = out["true"]
    for key, val, err, truth in (("sigma_a", m.sigma_a, m.sigma_a_err, sa_true),
                                 ("sigma_s", m.sigma_s, m.sigma_s_err, ss_true)):
        _, fitted, se, _ = rows[key]
        for c in range(3):
            f_doc, e_doc = float(fitted[c]), float(se[c])
            print(key, "RGB"[c], f"fitted {val[c]:.5g} +- {err[c]:.2g} (README {fitted[c]} +- {se[c]})")
            assert abs(val[c] - f_doc) <= printed_to(fitted[c]) + 0.2 * err[c], (key, c, val[c], f_doc)
            assert abs(err[c] - e_doc) <= printed_to(se[c]) + 0.2 * e_doc, (key, c, err[c], e_doc)
            assert abs((val[c] - truth[c]) / err[c]) <= within + 0.2, (key, c)  # the sentence, to its digit + 0.2
    assert np.all(np.isfinite(out["result"].rel_rmse))
