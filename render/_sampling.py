"""Counter-based random numbers, pixel sample patterns and direction sampling.

Every random number is a pure function of (seed, path index, dimension): the image does
not depend on chunk size, sharding or evaluation order, and the same seed gives the same
image bit for bit. The seed comes from an explicit `jax.random` key.

Pixel patterns: independent, stratified (jittered grid) and correlated multi-jittered
sampling (Kensler, "Correlated Multi-Jittered Sampling", Pixar tech memo 13-01, 2013).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _staging

_U32 = jnp.uint32


def _mix(x):
    """lowbias32 integer hash (C. Wellons, "Prospecting for hash functions", 2018)."""
    x = x ^ (x >> 16)
    x = x * _U32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * _U32(0x846CA68B)
    x = x ^ (x >> 16)
    return x


def hash3(a, b, c):
    a = jnp.asarray(a).astype(_U32)
    b = jnp.asarray(b).astype(_U32)
    c = jnp.asarray(c).astype(_U32)
    return _mix(_mix(_mix(a) ^ (b * _U32(0x9E3779B9))) ^ (c * _U32(0x85EBCA77)))


def to_unit(bits, dtype):
    """uint32 -> float in [0, 1) with 24 random bits (exactly representable in f32)."""
    return (bits >> 8).astype(dtype) * jnp.asarray(2.0**-24, dtype)


def uniform(seed, path, dim, dtype):
    """U[0,1) for (seed, path index, dimension); broadcasts over array arguments. Held
    (`_staging.hold`): computed once, not in every fusion that reads it."""
    return _staging.hold(to_unit(hash3(seed, path, dim), dtype))


def key_from_seed(seed: int):
    """``jax.random.key(seed)``, the same key, made without compiling anything where it
    can be: for JAX's default generator (threefry2x32) and a seed in [0, 2**32) its data
    is [0, seed], put on the device as it is (``jax.random.key`` compiles two small
    programs the first time, 0.1 s of a warm start). Any other seed or generator:
    ``jax.random.key(seed)``."""
    import numpy as np

    seed = int(seed)
    if jax.config.jax_default_prng_impl == "threefry2x32" and 0 <= seed < 2**32:
        data = jax.device_put(np.array([0, seed], np.uint32))
        return jax.random.wrap_key_data(data, impl="threefry2x32")
    return jax.random.key(seed)


def seed_from_key(key) -> jnp.ndarray:
    """A uint32 seed word from a jax.random key (typed or raw uint32[2])."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    key = jnp.asarray(key).astype(_U32).reshape(-1)
    return _mix(key[0] ^ _mix(key[-1] + _U32(0x632BE5AB)))


# -- Kensler 2013 -------------------------------------------------------------------------
def _permute(i, n, p):
    """Kensler's hashed permutation of i in [0, n) with pattern p (listing 3)."""
    n_static = int(n) if isinstance(n, (int, np.integer)) else None
    i = i.astype(_U32)
    n = jnp.asarray(n, _U32)
    p = p.astype(_U32)
    w = n - _U32(1)
    w = w | (w >> 1)
    w = w | (w >> 2)
    w = w | (w >> 4)
    w = w | (w >> 8)
    w = w | (w >> 16)

    def body(state):
        i, _ = state
        i = i ^ p
        i = i * _U32(0xE170893D)
        i = i ^ (p >> 16)
        i = i ^ ((i & w) >> 4)
        i = i ^ (p >> 8)
        i = i * _U32(0x0929EB3F)
        i = i ^ (p >> 23)
        i = i ^ ((i & w) >> 1)
        i = i * (_U32(1) | (p >> 27))
        i = i * _U32(0x6935FA69)
        i = i ^ ((i & w) >> 11)
        i = i * _U32(0x74DCB303)
        i = i ^ ((i & w) >> 2)
        i = i * _U32(0x9E501CC3)
        i = i ^ ((i & w) >> 2)
        i = i * _U32(0xC860A3DF)
        i = i & w
        i = i ^ (i >> 5)
        return i, i

    if n_static is not None and n_static & (n_static - 1) == 0:
        # n a power of two: the hash maps [0, n) onto itself, so the first round lands
        # in range (the cycle-walking below would stop there too)
        return (body((i, i))[0] + p) % n  # 2^32 a multiple of n: the sum may wrap
    # cycle-walking: each round lands in range with probability > 1/2; 16 fixed rounds
    # keep the loop static, and a final modulo maps any leftover into range.
    def round_(state, _):
        i, out = state
        j, _ = body((i, i))
        done = out < n
        out = jnp.where(done, out, j)
        return (j, out), None

    (_, out), _ = _staging.scan(round_, (i, jnp.full_like(i, 0xFFFFFFFF)), None, length=16)
    out = jnp.where(out < n, out, i % n)
    return (out + p % n) % n  # Kensler's (out + p) % n, without the wrap of out + p past 2^32


def _randfloat(i, p, dtype):
    i = i.astype(_U32) ^ p.astype(_U32)
    i = i ^ (i >> 17)
    i = i ^ (i >> 10)
    i = i * _U32(0xB36534E5)
    i = i ^ (i >> 12)
    i = i ^ (i >> 21)
    i = i * _U32(0x93FC4795)
    i = i ^ _U32(0xDF6E307F)
    i = i ^ (i >> 17)
    i = i * (_U32(1) | (p.astype(_U32) >> 18))
    return to_unit(i, dtype)


def cmj(s, n: int, p, dtype):
    """Correlated multi-jittered 2D sample s of n with pattern p (Kensler listing 6)."""
    m = int(np.ceil(np.sqrt(n)))
    nn = int(np.ceil(n / m))
    s = _permute(s, n, p * _U32(0x51633E2D))
    sx = _permute(s % m, m, p * _U32(0xA511E9B3))
    sy = _permute(s // m, nn, p * _U32(0x63D83595))
    jx = _randfloat(s, p * _U32(0xA399D265), dtype)
    jy = _randfloat(s, p * _U32(0x711AD6A5), dtype)
    x = ((s % m).astype(dtype) + (sy.astype(dtype) + jx) / nn) / m
    y = ((s // m).astype(dtype) + (sx.astype(dtype) + jy) / m) / nn
    return x, y


def stratified(s, n: int, u1, u2, dtype):
    """Jittered grid sample s of n: an m x ceil(n/m) grid, one jittered point per cell."""
    m = int(np.ceil(np.sqrt(n)))
    nn = int(np.ceil(n / m))
    return ((s % m).astype(dtype) + u1) / m, ((s // m).astype(dtype) + u2) / nn


# -- directions ----------------------------------------------------------------------------
def onb(n):
    """Orthonormal basis (s, t) around unit n (Duff et al., JCGT 2017, "Building an
    Orthonormal Basis, Revisited")."""
    sign = jnp.where(n[..., 2] >= 0, 1.0, -1.0).astype(n.dtype)
    a = -1 / (sign + n[..., 2])
    b = n[..., 0] * n[..., 1] * a
    s = jnp.stack([1 + sign * n[..., 0] ** 2 * a, sign * b, -sign * n[..., 0]], axis=-1)
    t = jnp.stack([b, sign + n[..., 1] ** 2 * a, -n[..., 1]], axis=-1)
    return s, t


def unit_circle(u):
    """(cos 2 pi u, sin 2 pi u) for u in [0, 1]: the azimuth of every sampled direction.

    In float32, polynomials that XLA's CPU backend vectorises with the code around them:
    its `cos` and `sin` are a call of libm's scalar `sincosf` per element, which took 12 %
    of the random walk's scattering step (`perf`; docs/benchmarks.md "Sines and cosines
    of the azimuth"). The quadrant comes from 4u exactly (a product by 4 and an integer
    subtracted: no rounding), the angle left is in [-pi/4, pi/4], and Cephes' minimax
    polynomials of `sinf` and `cosf` there are within 1.2e-7 of the exact values. In
    float64, `jnp.cos` and `jnp.sin`."""
    u = jnp.asarray(u)
    if u.dtype == jnp.float64:
        phi = 2 * jnp.pi * u
        return jnp.cos(phi), jnp.sin(phi)
    v = 4 * u
    k = jnp.round(v)
    x = (v - k) * np.float32(np.pi / 2)
    x2 = x * x
    s = x + x * x2 * (-1.6666654611e-1 + x2 * (8.3321608736e-3 + x2 * -1.9515295891e-4))
    c = 1 - 0.5 * x2 + x2 * x2 * (4.166664568298827e-2 + x2 * (-1.388731625493765e-3 + x2 * 2.443315711809948e-5))
    q = k.astype(jnp.int32) & 3  # phi = q pi / 2 + x
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    return cos, sin


def cosine_hemisphere(u1, u2, n):
    """Cosine-weighted direction about n; pdf = cos / pi."""
    r = jnp.sqrt(u1)
    cp, sp = unit_circle(u2)
    z = jnp.sqrt(jnp.maximum(1 - u1, 0))
    s, t = onb(n)
    return (r * cp)[..., None] * s + (r * sp)[..., None] * t + z[..., None] * n


def uniform_sphere(u1, u2):
    """Uniform direction on the sphere; pdf = 1 / (4 pi)."""
    z = 1 - 2 * u1
    r = jnp.sqrt(jnp.maximum(1 - z * z, 0))
    cp, sp = unit_circle(u2)
    return jnp.stack([r * cp, r * sp, z], axis=-1)


def uniform_cone(u1, u2, axis, cos_max):
    """Uniform direction in the cone of half-angle acos(cos_max) about axis;
    pdf = 1 / (2 pi (1 - cos_max))."""
    cos_t = 1 - u1 * (1 - cos_max)
    sin_t = jnp.sqrt(jnp.maximum(1 - cos_t * cos_t, 0))
    cp, sp = unit_circle(u2)
    s, t = onb(axis)
    return (sin_t * cp)[..., None] * s + (sin_t * sp)[..., None] * t + cos_t[..., None] * axis
