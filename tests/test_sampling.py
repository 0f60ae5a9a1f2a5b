"""Kensler's correlated multi-jittered sampling (render/_sampling.py): the hashed
permutation is a permutation of [0, n) for every n and pattern, and where n is a static
power of two its single round equals the cycle-walking loop that a traced n runs; the
azimuths' cosine and sine."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from render import _sampling

PATTERNS = jnp.asarray([0, 1, 0x5EED, 0xDEADBEEF, 0x12345678, 0xFFFFFFFF], jnp.uint32)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6, 10, 16, 32, 64, 100, 256])
def test_permute_is_a_permutation_for_every_pattern(n):
    i = jnp.arange(n, dtype=jnp.uint32)
    for p in PATTERNS:
        out = np.asarray(_sampling._permute(i, n, jnp.full((n,), p)))
        assert sorted(out.tolist()) == list(range(n)), (n, int(p))


@pytest.mark.parametrize("n", [1, 2, 4, 16, 64, 1024])
def test_static_power_of_two_equals_the_cycle_walk(n):
    """The shortcut for a static power of two against the loop run for the same n given
    as an array (not static: the 16 rounds of cycle-walking)."""
    i = jnp.arange(n, dtype=jnp.uint32)
    for p in PATTERNS:
        pp = jnp.full((n,), p)
        fast = np.asarray(_sampling._permute(i, n, pp))
        walked = np.asarray(_sampling._permute(i, jnp.asarray(n, jnp.uint32), pp))
        np.testing.assert_array_equal(fast, walked)


def test_cmj_points_are_stratified_in_both_axes():
    """16 samples of one pixel: one in each of the 4x4 cells, and one in each of the 16
    columns and rows of width 1/16 (the multi-jittered property)."""
    s = jnp.arange(16, dtype=jnp.uint32)
    for p in PATTERNS:
        x, y = (np.asarray(a) for a in _sampling.cmj(s, 16, jnp.full((16,), p), jnp.float32))
        assert ((x >= 0) & (x < 1) & (y >= 0) & (y < 1)).all()
        cells = (np.floor(x * 4) * 4 + np.floor(y * 4)).astype(int)
        assert sorted(cells.tolist()) == list(range(16))
        assert sorted(np.floor(x * 16).astype(int).tolist()) == list(range(16))
        assert sorted(np.floor(y * 16).astype(int).tolist()) == list(range(16))


def test_unit_circle_is_cos_and_sin_of_two_pi_u():
    """The sampled azimuths' (cos 2 pi u, sin 2 pi u) in float32 are polynomials after an
    exact quadrant reduction (`unit_circle`): within 1.2e-7 of the exact values over
    [0, 1] (the quadrant boundaries, both ends and the largest float below 1 included),
    nearer than float32's own cos(2 pi u) (whose 2 pi u is rounded), and of unit length
    to 2e-7. In float64 they are jnp.cos and jnp.sin."""
    from render._sampling import unit_circle

    u = np.concatenate([np.linspace(0, 1, 400_001, dtype=np.float32), np.arange(9, dtype=np.float32) / 8,
                        [np.nextafter(np.float32(1), np.float32(0)), np.float32(1e-8)]])
    c, s = jax.jit(unit_circle)(jnp.asarray(u))
    assert c.dtype == s.dtype == jnp.float32
    phi = 2 * np.pi * u.astype(np.float64)
    c, s = np.asarray(c, np.float64), np.asarray(s, np.float64)
    assert np.abs(c - np.cos(phi)).max() < 1.2e-7
    assert np.abs(s - np.sin(phi)).max() < 1.2e-7
    assert np.abs(c * c + s * s - 1).max() < 2e-7
    with jax.enable_x64(True):
        u64 = jnp.asarray(u, jnp.float64)
        c64, s64 = unit_circle(u64)
        np.testing.assert_array_equal(np.asarray(c64), np.cos(2 * np.pi * np.asarray(u64)))
        np.testing.assert_array_equal(np.asarray(s64), np.sin(2 * np.pi * np.asarray(u64)))
