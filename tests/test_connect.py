"""Refracted next-event connections (render/_connect.py) against independent references.

Every reference here is written in numpy from the geometry alone: Snell's law and
coplanarity recomputed from the returned point, a dense brute-force minimisation of the
optical path over the surface, the closed form of a point source under a flat
interface, a finite-difference ray tube and a Monte Carlo count of refracted rays for
the sphere, and finite differences for the gradients.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from render import _connect as C

ETAS = (0.75, 1.0, 1.33, 1.5)
NB = 128  # one batch size: every test re-uses the same compiled programs


# -- independent numpy geometry --------------------------------------------------------
def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _np_refract_in(w, n, eta):
    """Snell refraction of direction w entering through outward normal n (numpy)."""
    cos_o = -np.sum(w * n, -1, keepdims=True)
    tang = w + cos_o * n  # tangential part of w
    t_in = tang / eta
    cos_i = np.sqrt(1 - np.sum(t_in * t_in, -1, keepdims=True))
    return t_in - cos_i * n


def _np_sphere_entry(o, w, c, R):
    f = o - c
    b = np.sum(f * w, -1, keepdims=True)
    disc = b * b - (np.sum(f * f, -1, keepdims=True) - R * R)
    t = -b - np.sqrt(disc)
    return o + t * w


def _sphere_configs(n, seed, eta_choices=ETAS):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(n, 3)) * 0.5
    R = rng.uniform(0.5, 2.0, n)
    x = c + R[:, None] * _unit(rng.normal(size=(n, 3))) * rng.uniform(0, 0.98, n)[:, None] ** (1 / 3)
    y = c + R[:, None] * _unit(rng.normal(size=(n, 3))) * rng.uniform(1.05, 6.0, n)[:, None]
    eta = rng.choice(eta_choices, n)
    return x, y, c, R, eta


sphere_point = jax.jit(jax.vmap(C.sphere_point))
sphere_direction = jax.jit(jax.vmap(C.sphere_direction))
plane_point = jax.jit(jax.vmap(C.plane_point))
plane_direction = jax.jit(jax.vmap(C.plane_direction))


def _check_snell(conn, x, target, eta, distant, normal_fn):
    """Snell, coplanarity and consistency of the returned fields, recomputed from p."""
    p = np.asarray(conn.p)
    n = normal_fn(p)
    d_in = _unit(p - x)
    d_out = np.broadcast_to(target, p.shape) if distant else _unit(target - p)
    np.testing.assert_allclose(conn.d_in, d_in, atol=1e-10)
    np.testing.assert_allclose(conn.d_out, d_out, atol=1e-10)
    np.testing.assert_allclose(conn.normal, n, atol=1e-10)
    sin_in = np.linalg.norm(np.cross(n, d_in), axis=-1)
    sin_out = np.linalg.norm(np.cross(n, d_out), axis=-1)
    np.testing.assert_allclose(eta * sin_in, sin_out, atol=1e-9)
    # coplanar: d_in, d_out and n span a plane
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(d_in, d_out), n), 0, atol=1e-9)
    assert np.all(np.sum(n * d_in, -1) > 0) and np.all(np.sum(n * d_out, -1) > 0)
    np.testing.assert_allclose(conn.dist_in, np.linalg.norm(p - x, axis=-1), rtol=1e-12)


# -- sphere ----------------------------------------------------------------------------
def test_sphere_point_snell_and_surface():
    x, y, c, R, eta = _sphere_configs(NB, seed=1)
    conn = sphere_point(x, y, c, R, eta)
    v = np.asarray(conn.valid)
    assert v.mean() > 0.6, v.mean()  # most configurations are lit
    assert np.all(v[eta <= 1])  # from a denser outside every inside point is lit
    np.testing.assert_allclose(np.linalg.norm(np.asarray(conn.p) - c, axis=-1)[v], R[v], rtol=1e-12)
    sub = lambda a: a[v]
    conn_v = jax.tree_util.tree_map(sub, conn)
    _check_snell(conn_v, x[v], y[v], eta[v], False, lambda p: _unit(p - c[v]))
    # coplanar with the centre, x and y
    det = np.einsum("ij,ij->i", np.cross(x[v] - c[v], y[v] - c[v]), np.asarray(conn_v.p) - c[v])
    np.testing.assert_allclose(det, 0, atol=1e-9)
    np.testing.assert_allclose(conn_v.dist_out, np.linalg.norm(y[v] - np.asarray(conn_v.p), axis=-1), rtol=1e-12)
    assert np.all(np.asarray(conn.G)[~v] == 0) and np.all(np.asarray(conn.G)[v] > 0)


def test_sphere_direction_snell():
    x, y, c, R, eta = _sphere_configs(NB, seed=2)
    w = -_unit(y - c + np.random.default_rng(3).normal(size=y.shape))
    conn = sphere_direction(x, w, c, R, eta)
    v = np.asarray(conn.valid)
    assert v.mean() > 0.6
    conn_v = jax.tree_util.tree_map(lambda a: a[v], conn)
    _check_snell(conn_v, x[v], -w[v], eta[v], True, lambda p: _unit(p - c[v]))
    assert np.all(np.isinf(np.asarray(conn.dist_out)))


def _brute_force_min(x, y, c, R, eta, distant, n=500):
    """Minimum of the optical path over the cap of the sphere that the light sees."""
    e1 = _unit(-y) if distant else _unit(y - c)
    alpha = np.pi / 2 if distant else np.arccos(R / np.linalg.norm(y - c))
    a = np.cross(e1, [0.0, 0.0, 1.0] if abs(e1[2]) < 0.9 else [1.0, 0.0, 0.0])
    a = _unit(a)
    b = np.cross(e1, a)
    th = np.linspace(0, alpha, n)[:, None]
    ps = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)[None, :]
    nrm = np.cos(th)[..., None] * e1 + np.sin(th)[..., None] * (np.cos(ps)[..., None] * a + np.sin(ps)[..., None] * b)
    P = c + R * nrm
    L = eta * np.linalg.norm(P - x, axis=-1)
    L = L - P @ (-y) if distant else L + np.linalg.norm(y - P, axis=-1)
    i, j = np.unravel_index(np.argmin(L), L.shape)
    return P[i, j], L[i, j], i, n


@pytest.mark.parametrize("distant", [False, True])
def test_sphere_minimises_optical_path(distant):
    x, y, c, R, eta = _sphere_configs(NB, seed=4 + distant, eta_choices=(1.33, 1.5, 0.75))
    if distant:
        w = -_unit(y - c)
        conn = sphere_direction(x, w, c, R, eta)
    else:
        conn = sphere_point(x, y, c, R, eta)
    checked = 0
    for k in range(24):
        target = w[k] if distant else y[k]
        P, Lb, i, n = _brute_force_min(x[k], target, c[k], R[k], eta[k], distant)
        p = np.asarray(conn.p[k])
        L = eta[k] * np.linalg.norm(p - x[k]) + (-(p @ -w[k]) if distant else np.linalg.norm(y[k] - p))
        if i < n - 3:  # the minimum over the lit cap is interior: a true stationary point
            assert bool(conn.valid[k])
            assert L <= Lb + 1e-12
            assert np.linalg.norm(P - p) < 0.02 * R[k]
            checked += 1
        elif bool(conn.valid[k]):  # a valid answer is never beaten inside its cap by much
            assert L <= Lb + 1e-3 * R[k]
    assert checked >= 12


def _fd_tube_G_point(y, p, x, c, R, eta, h=1e-6):
    """Finite-difference ray tube: perturb the emission direction at y, trace with
    numpy (sphere entry, Snell), cut with the plane through x perpendicular to the
    arriving ray, and divide solid angle by area."""
    w0 = _unit(p - y)
    a = _unit(np.cross(w0, [0.3, 0.5, 0.8]))
    b = np.cross(w0, a)

    def land(u, v):
        w = _unit(w0 + u * a + v * b)
        q = _np_sphere_entry(y, w, c, R)
        r = _np_refract_in(w, _unit(q - c), eta)
        return q, r

    q0, r0 = land(0, 0)
    d = -r0
    ea = _unit(np.cross(d, [0.3, 0.5, 0.8]))
    eb = np.cross(d, ea)

    def pos(u, v):
        q, r = land(u, v)
        s = np.dot(x - q, d) / np.dot(r, d)
        rel = q + s * r - x
        return np.array([rel @ ea, rel @ eb])

    Ju = (pos(h, 0) - pos(-h, 0)) / (2 * h)
    Jv = (pos(0, h) - pos(0, -h)) / (2 * h)
    return 1 / abs(Ju[0] * Jv[1] - Ju[1] * Jv[0]), np.linalg.norm(q0 + np.dot(x - q0, d) / np.dot(r0, d) * r0 - x)


def test_sphere_G_finite_difference_ray_tube():
    x, y, c, R, eta = _sphere_configs(NB, seed=6, eta_choices=(1.33, 1.5, 0.75))
    conn = sphere_point(x, y, c, R, eta)
    n = 0
    for k in np.nonzero(np.asarray(conn.valid))[0][:40]:
        G_fd, miss = _fd_tube_G_point(y[k], np.asarray(conn.p[k]), x[k], c[k], R[k], eta[k])
        assert miss < 1e-9 * R[k]  # the traced central ray lands on x
        np.testing.assert_allclose(float(conn.G[k]), G_fd, rtol=1e-5)
        n += 1
    assert n == 40


def test_sphere_G_monte_carlo():
    """Shoot rays from y into a cone about the connection, refract them at the sphere
    (numpy), count those crossing a small disc about x perpendicular to the arriving
    ray: hits / N * cone solid angle / disc area estimates G."""
    rng = np.random.default_rng(7)
    cases = [
        (np.array([0.3, -0.2, 0.1]), np.array([2.5, 1.0, -0.5]), 1.33),
        (np.array([-0.5, 0.4, 0.2]), np.array([0.0, 1.6, 1.2]), 1.5),
        (np.array([0.1, 0.6, -0.3]), np.array([-3.0, 0.2, 0.4]), 0.75),
    ]
    c, R = np.zeros(3), 1.0
    for x, y, eta in cases:
        conn = C.sphere_point(jnp.asarray(x), jnp.asarray(y), jnp.asarray(c), R, eta)
        assert bool(conn.valid)
        G_fd, _ = _fd_tube_G_point(y, np.asarray(conn.p), x, c, R, eta)
        eps = 0.02 * R  # disc radius
        # a cone 4x the solid angle of the disc's pre-image (sized by the FD ray tube)
        omega = 4 * np.pi * eps**2 * G_fd
        cos_max = 1 - omega / (2 * np.pi)
        N = 150_000
        w0 = _unit(np.asarray(conn.p) - y)
        a = _unit(np.cross(w0, [0.3, 0.5, 0.8]))
        b = np.cross(w0, a)
        cz = 1 - rng.uniform(size=N) * (1 - cos_max)
        sz = np.sqrt(1 - cz * cz)
        ph = rng.uniform(size=N) * 2 * np.pi
        w = cz[:, None] * w0 + sz[:, None] * (np.cos(ph)[:, None] * a + np.sin(ph)[:, None] * b)
        q = _np_sphere_entry(np.broadcast_to(y, w.shape), w, c, R)
        r = _np_refract_in(w, _unit(q - c), eta)
        d = np.asarray(conn.d_in)
        s = ((x - q) @ d) / (r @ d)
        rel = q + s[:, None] * r - x
        hits = np.sum(np.linalg.norm(rel, axis=-1) < eps)
        G_mc = hits / N * omega / (np.pi * eps**2)
        sigma = G_mc / np.sqrt(hits)
        assert hits > 20_000
        # binomial noise (4 sigma) plus the disc's curvature (eps^2 / R^2 relative)
        assert abs(float(conn.G) - G_mc) < 4 * sigma + 2 * (eps / R) ** 2 * G_mc, (float(conn.G), G_mc, sigma)


def test_eta_one_is_the_straight_line():
    x, y, c, R, _ = _sphere_configs(NB, seed=8)
    one = np.ones(len(x))
    conn = sphere_point(x, y, c, R, one)
    assert np.all(conn.valid)
    r = np.linalg.norm(y - x, axis=-1)
    np.testing.assert_allclose(conn.G, 1 / r**2, rtol=1e-9)
    np.testing.assert_allclose(conn.d_in, _unit(y - x), atol=1e-9)
    np.testing.assert_allclose(conn.dist_in + conn.dist_out, r, rtol=1e-10)
    w = -_unit(y - c)
    conn = sphere_direction(x, w, c, R, one)
    assert np.all(conn.valid)
    np.testing.assert_allclose(conn.G, 1, rtol=1e-9)
    np.testing.assert_allclose(conn.d_in, -w, atol=1e-9)
    # plane
    xp, yp, nrm, pt = _plane_configs(NB, seed=9)
    conn = plane_point(xp, yp, pt, nrm, np.ones(NB))
    r = np.linalg.norm(yp - xp, axis=-1)
    np.testing.assert_allclose(conn.G, 1 / r**2, rtol=1e-9)


def _summary(conn):
    """A scalar of every finite field, to differentiate."""
    return jnp.sum(conn.p) + conn.G + conn.cos_out + conn.cos_in + conn.dist_in + jnp.sum(conn.d_in) + jnp.sum(conn.d_out)


def test_shadow_is_invalid_with_finite_gradients():
    # y just above the north pole, x near the equator at the surface: the entering rays
    # bend towards the normal (eta > 1) and cannot reach it
    c = jnp.zeros(3)
    cases = (
        (C.sphere_point, (jnp.array([0.96, 0.0, -0.1]), jnp.array([0.0, 0.0, 1.05]), c, 1.0, 1.5)),
        (C.sphere_direction, (jnp.array([0.96, 0.0, -0.2]), jnp.array([0.0, 0.0, -1.0]), c, 1.0, 1.5)),
        # y inside the plane's medium; a directional light under TIR (eta < 1)
        (C.plane_point, (jnp.array([0.0, 0.0, -1.0]), jnp.array([0.0, 0.0, -2.0]), c, jnp.array([0.0, 0.0, 1.0]), 1.33)),
        (C.plane_direction, (jnp.array([0.0, 0.0, -1.0]), jnp.asarray(_unit(np.array([0.9, 0.0, -0.1]))), c, jnp.array([0.0, 0.0, 1.0]), 0.75)),
    )
    for fn, args in cases:
        out = fn(*args)
        assert not bool(out.valid) and float(out.G) == 0, fn
        assert all(np.all(np.isfinite(np.asarray(t))) for t in out._replace(dist_out=0.0)), fn
        g = jax.jit(jax.grad(lambda *a: _summary(fn(*a)), argnums=(0, 1, 2, 3, 4)))(*args)
        assert all(np.all(np.isfinite(np.asarray(t))) for t in g), fn


# -- plane -----------------------------------------------------------------------------
def _plane_configs(n, seed):
    rng = np.random.default_rng(seed)
    nrm = _unit(rng.normal(size=(n, 3)))
    pt = rng.normal(size=(n, 3))
    t1 = _unit(np.cross(nrm, rng.normal(size=(n, 3))))
    x = pt - rng.uniform(0.05, 2.0, n)[:, None] * nrm + rng.normal(size=(n, 1)) * t1
    y = pt + rng.uniform(0.05, 3.0, n)[:, None] * nrm + rng.normal(size=(n, 3)) * 1.5
    y = y + np.maximum(0.05 - np.sum((y - pt) * nrm, -1), 0)[:, None] * nrm
    return x, y, nrm, pt


def _plane_G_closed_form(hx, hy, D, eta):
    """Point source at height hy over a flat interface, receiver at depth hx and
    lateral distance D: with rho(theta_y) = hy tan(theta_y) + hx tan(theta_x),
    sin(theta_y) = eta sin(theta_x), dA_perp = rho drho dpsi cos(theta_x) and
    d omega = sin(theta_y) dtheta_y dpsi, so G = sin / (rho cos_x drho/dtheta_y)."""
    lo, hi = 0.0, np.pi / 2 * (1 if eta >= 1 else 1)
    sin_max = min(1.0, eta)
    hi = np.arcsin(sin_max) if eta < 1 else np.pi / 2

    def rho(ty):
        tx = np.arcsin(np.sin(ty) / eta)
        return hy * np.tan(ty) + hx * np.tan(tx), tx

    for _ in range(200):  # bisection on rho(theta_y) = D
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rho(mid)[0] < D else (lo, mid)
    ty = 0.5 * (lo + hi)
    r, tx = rho(ty)
    drho = hy / np.cos(ty) ** 2 + hx / np.cos(tx) ** 2 * np.cos(ty) / (eta * np.cos(tx))
    return np.sin(ty) / (r * np.cos(tx) * drho), ty, tx


def test_plane_point_snell_and_closed_form_G():
    x, y, nrm, pt = _plane_configs(NB, seed=10)
    eta = np.random.default_rng(11).choice(ETAS, len(x))
    conn = plane_point(x, y, pt, nrm, eta)
    assert np.all(conn.valid)
    _check_snell(conn, x, y, eta, False, lambda p: nrm)
    np.testing.assert_allclose(np.sum((np.asarray(conn.p) - pt) * nrm, -1), 0, atol=1e-12)
    for k in range(40):
        hx = -np.dot(x[k] - pt[k], nrm[k])
        hy = np.dot(y[k] - pt[k], nrm[k])
        lat = (y[k] - x[k]) - np.dot(y[k] - x[k], nrm[k]) * nrm[k]
        G, ty, tx = _plane_G_closed_form(hx, hy, np.linalg.norm(lat), eta[k])
        np.testing.assert_allclose(float(conn.G[k]), G, rtol=1e-8)
        np.testing.assert_allclose(float(conn.cos_out[k]), np.cos(ty), rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(float(conn.cos_in[k]), np.cos(tx), rtol=1e-8, atol=1e-12)


def test_plane_direction_closed_form():
    x, y, nrm, pt = _plane_configs(NB, seed=12)
    eta = np.random.default_rng(13).choice(ETAS, len(x))
    w = _unit(pt - y)  # travelling into the surface
    conn = plane_direction(x, w, pt, nrm, eta)
    cos_o = -np.sum(w * nrm, -1)
    sin_i = np.sqrt(1 - cos_o**2) / eta
    lit = sin_i < 1
    assert np.all(np.asarray(conn.valid) == lit) and lit.sum() > 60
    cos_i = np.sqrt(1 - sin_i[lit] ** 2)
    np.testing.assert_allclose(np.asarray(conn.G)[lit], cos_o[lit] / cos_i, rtol=1e-10)
    sub = jax.tree_util.tree_map(lambda a: a[lit], conn)
    _check_snell(sub, x[lit], -w[lit], eta[lit], True, lambda p: nrm[lit])


# -- gradients -------------------------------------------------------------------------
_JITTED = {}


def _fd_check(fn, args, key, h=1e-6, rtol=1e-5):
    """Forward- and reverse-mode Jacobians of (p, G, cos_out, dist_in, d_in) along a
    random direction of every argument vs central differences."""

    def outs(*a):
        c = fn(*a)
        return jnp.concatenate([c.p, c.G[None], c.cos_out[None], c.dist_in[None], c.d_in])

    prim = [jnp.asarray(a, jnp.float64) for a in args]
    argnums = tuple(range(len(prim)))
    if fn not in _JITTED:
        _JITTED[fn] = (jax.jit(outs), jax.jit(jax.jacfwd(outs, argnums=argnums)), jax.jit(jax.jacrev(outs, argnums=argnums)))
    f, jacf, jacr = _JITTED[fn]
    assert bool(jax.jit(fn)(*prim).valid)
    Jf, Jr = jacf(*prim), jacr(*prim)
    rng = np.random.default_rng(key)
    for i in argnums:
        t = rng.normal(size=np.shape(prim[i]))
        jf = np.asarray(Jf[i]).reshape(9, -1) @ t.reshape(-1)
        jr = np.asarray(Jr[i]).reshape(9, -1) @ t.reshape(-1)
        up = [a + h * t if j == i else a for j, a in enumerate(prim)]
        dn = [a - h * t if j == i else a for j, a in enumerate(prim)]
        fd = (np.asarray(f(*up)) - np.asarray(f(*dn))) / (2 * h)
        scale = np.abs(fd) + 1e-3 * np.max(np.abs(fd)) + 1e-8
        assert np.all(np.abs(jf - fd) <= rtol * scale + 1e-7), (i, jf, fd)
        np.testing.assert_allclose(jr, jf, rtol=1e-8, atol=1e-10)


def _sphere_direction_unit(x, w, c, R, eta):
    return C.sphere_direction(x, w / jnp.linalg.norm(w), c, R, eta)


def _plane_point_unit(x, y, q, n, eta):
    return C.plane_point(x, y, q, n / jnp.linalg.norm(n), eta)


def _plane_direction_unit(x, w, q, n, eta):
    return C.plane_direction(x, w / jnp.linalg.norm(w), q, n / jnp.linalg.norm(n), eta)


@pytest.mark.parametrize("eta", [1.33, 0.8])
def test_gradients_sphere(eta):
    x = jnp.array([0.2, -0.3, 0.1])
    y = jnp.array([2.0, 1.2, -0.7])
    c = jnp.array([0.05, 0.02, -0.03])
    _fd_check(C.sphere_point, (x, y, c, jnp.asarray(1.1), jnp.asarray(eta)), 0)
    w = -_unit(np.array([1.0, 0.4, -0.2]))
    _fd_check(_sphere_direction_unit, (x, jnp.asarray(w), c, jnp.asarray(1.1), jnp.asarray(eta)), 1)


@pytest.mark.parametrize("eta", [1.33, 0.8])
def test_gradients_plane(eta):
    x = jnp.array([0.2, -0.3, -0.4])
    y = jnp.array([1.5, 0.7, 1.1])
    pt = jnp.array([0.1, 0.0, 0.05])
    nrm = jnp.asarray(_unit(np.array([0.1, -0.05, 1.0])))
    _fd_check(_plane_point_unit, (x, y, pt, nrm, jnp.asarray(eta)), 2)
    w = jnp.asarray(_unit(np.array([-0.3, 0.2, -1.0])))
    _fd_check(_plane_direction_unit, (x, w, pt, nrm, jnp.asarray(eta)), 3)


def test_area_factor_and_render_scale():
    x = jnp.array([0.2, -0.3, 0.1])
    y = jnp.array([2.0, 1.2, -0.7])
    conn = C.sphere_point(x, y, jnp.zeros(3), 1.0, 1.33)
    n_y = -conn.d_out  # facing the connection
    np.testing.assert_allclose(C.area_factor(conn, n_y), conn.G, rtol=1e-12)
    tilted = _unit(np.asarray(n_y) + np.array([0.3, 0.0, 0.0]))
    np.testing.assert_allclose(C.area_factor(conn, jnp.asarray(tilted)), conn.G * np.dot(tilted, -np.asarray(conn.d_out)), rtol=1e-12)
    assert float(C.area_factor(conn, -n_y)) == 0
    np.testing.assert_allclose(C.render_scale(1.33), 1 / 1.33**2)
