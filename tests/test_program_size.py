"""benchmarks/program_size.py's count of copied instructions, on programs whose fusions
are known: a cheap producer read by two reductions is compiled into both of them (a copy
of each of its instructions), two reductions of their own producers copy nothing."""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))


def _hlo(f, x):
    return jax.jit(f).lower(x).compile().as_text()


def test_a_producer_in_two_fusions_is_counted_as_copies_of_its_own_source_line():
    from program_size import copies

    x = jnp.arange(24.0, dtype=jnp.float32).reshape(4, 6)

    def shared(x):
        y = x * 3.0 + 1.0  # read by both reductions: fused into each
        return jnp.sum(y, axis=1), jnp.max(y, axis=1)

    def apart(x):
        return jnp.sum(x * 3.0, axis=1), jnp.max(x + 1.0, axis=1)

    total, dup, where = copies(_hlo(shared, x))
    assert dup >= 2 and total >= dup + 2, (total, dup, where)  # the multiply and the add, once more each
    line = [k for k in where if k.startswith("tests/test_program_size.py:")]
    assert line and sum(where[k] for k in line) == dup, where
    total, dup, where = copies(_hlo(apart, x))
    assert total >= 4 and dup == 0, (total, dup, where)
