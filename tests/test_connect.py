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


def _brute_force_min(x, y, c, R, eta, distant, n=300):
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


def _fd_tube_G_point(y, p, x, c, R, eta, h=1e-6, entry=None):
    """Finite-difference ray tube: perturb the emission direction at y, trace with
    numpy (entry into the surface, Snell), cut with the plane through x perpendicular
    to the arriving ray, and divide solid angle by area. `entry(o, w)` gives the
    entry point and outward normal (default: the sphere c, R)."""
    if entry is None:
        entry = lambda o, w: (lambda q: (q, _unit(q - c)))(_np_sphere_entry(o, w, c, R))
    w0 = _unit(p - y)
    a = _unit(np.cross(w0, [0.3, 0.5, 0.8]))
    b = np.cross(w0, a)

    def land(u, v):
        w = _unit(w0 + u * a + v * b)
        q, n = entry(y, w)
        r = _np_refract_in(w, n, eta)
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
    rows = lambda k: np.resize(np.array([case[k] for case in cases]), (NB,) + np.shape(cases[0][k]))
    batch = sphere_point(rows(0), rows(1), np.zeros((NB, 3)), np.full(NB, R), rows(2))  # the batched program
    for i, (x, y, eta) in enumerate(cases):
        conn = jax.tree_util.tree_map(lambda a: a[i], batch)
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
    lo = 0.0
    hi = np.arcsin(eta) if eta < 1 else np.pi / 2  # theta_y beyond arcsin(eta) cannot enter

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


def _outs(fn):
    """(p, G, cos_out, dist_in, d_in, valid) of a connection as one vector."""

    def outs(*a):
        c = fn(*a)
        return jnp.concatenate([c.p, c.G[None], c.cos_out[None], c.dist_in[None], c.d_in, c.valid[None].astype(c.G.dtype)])

    return outs


def _programs(fn, nargs):
    """Compiled value, forward-mode Jacobian and reverse-mode gradient programs of
    `fn`, compiled once per function (every eta and configuration re-uses them)."""
    if fn not in _JITTED:
        outs = _outs(fn)
        argnums = tuple(range(nargs))
        wts = jnp.arange(1.0, 11.0)
        _JITTED[fn] = (
            jax.jit(outs),
            jax.jit(jax.jacfwd(outs, argnums=argnums)),
            jax.jit(jax.grad(lambda *a: jnp.sum(outs(*a) * wts), argnums=argnums)),
        )
    return _JITTED[fn]


def _fd_check(fn, args, key, h=1e-6, rtol=1e-5, reverse=False):
    """The forward-mode Jacobian of (p, G, cos_out, dist_in, d_in) along a random
    direction of every argument vs central differences; with `reverse`, the
    reverse-mode gradient must agree with it too."""
    prim = [jnp.asarray(a, jnp.float64) for a in args]
    f, jacf, gradr = _programs(fn, len(prim))
    assert float(f(*prim)[-1]) == 1  # valid
    Jf = jacf(*prim)
    rng = np.random.default_rng(key)
    for i in range(len(prim)):
        t = rng.normal(size=np.shape(prim[i]))
        jf = (np.asarray(Jf[i]).reshape(10, -1) @ t.reshape(-1))[:9]
        up = [a + h * t if j == i else a for j, a in enumerate(prim)]
        dn = [a - h * t if j == i else a for j, a in enumerate(prim)]
        fd = ((np.asarray(f(*up)) - np.asarray(f(*dn))) / (2 * h))[:9]
        scale = np.abs(fd) + 1e-3 * np.max(np.abs(fd)) + 1e-8
        assert np.all(np.abs(jf - fd) <= rtol * scale + 1e-7), (i, jf, fd)
    if reverse:
        gr = gradr(*prim)
        for i in range(len(prim)):
            expect = np.tensordot(np.arange(1.0, 11.0), np.asarray(Jf[i]), axes=1)
            np.testing.assert_allclose(np.asarray(gr[i]), expect, rtol=1e-8, atol=1e-10)


def _sphere_direction_unit(x, w, c, R, eta):
    return C.sphere_direction(x, w / jnp.linalg.norm(w), c, R, eta)


def _plane_point_unit(x, y, q, n, eta):
    return C.plane_point(x, y, q, n / jnp.linalg.norm(n), eta)


def _plane_direction_unit(x, w, q, n, eta):
    return C.plane_direction(x, w / jnp.linalg.norm(w), q, n / jnp.linalg.norm(n), eta)


def _cylinder_side_point(x, y, base, axis, R, h, eta):
    return jax.tree_util.tree_map(lambda a: a[0], C.cylinder_point(x, y, base, axis / jnp.linalg.norm(axis), R, h, eta))


def _cylinder_top_direction(x, w, base, axis, R, h, eta):
    conn = C.cylinder_direction(x, w / jnp.linalg.norm(w), base, axis / jnp.linalg.norm(axis), R, h, eta)
    return jax.tree_util.tree_map(lambda a: a[2], conn)


def _cylinder_side_direction(x, w, base, axis, R, h, eta):
    conn = C.cylinder_direction(x, w / jnp.linalg.norm(w), base, axis / jnp.linalg.norm(axis), R, h, eta)
    return jax.tree_util.tree_map(lambda a: a[0], conn)


_Z = jnp.array([0.0, 0.0, 1.0])


def _grad_cases(eta):
    """name -> (function, a lit configuration, one in shadow with the same shapes)."""
    x = jnp.array([0.2, -0.3, 0.1])
    c = jnp.array([0.05, 0.02, -0.03])
    xp = jnp.array([0.2, -0.3, -0.4])
    pt = jnp.array([0.1, 0.0, 0.05])
    nrm = jnp.asarray(_unit(np.array([0.1, -0.05, 1.0])))
    o = jnp.zeros(3)
    ax = jnp.asarray(_unit(np.array([0.1, 0.2, 1.0])))
    xc = jnp.array([0.1, 0.2, 0.8])
    return {
        # shadow: y over the north pole, x near the equator at the surface (eta > 1
        # bends the entering rays towards the normal)
        "sphere_point": (C.sphere_point, (x, jnp.array([2.0, 1.2, -0.7]), c, 1.1, eta),
                         (jnp.array([0.96, 0.0, -0.1]), jnp.array([0.0, 0.0, 1.05]), o, 1.0, 1.5)),
        "sphere_direction": (_sphere_direction_unit, (x, jnp.asarray(-_unit(np.array([1.0, 0.4, -0.2]))), c, 1.1, eta),
                             (jnp.array([0.96, 0.0, -0.2]), -_Z, o, 1.0, 1.5)),
        # shadow: y inside the medium; a directional light under TIR (eta < 1)
        "plane_point": (_plane_point_unit, (xp, jnp.array([1.5, 0.7, 1.1]), pt, nrm, eta),
                        (-_Z, -2 * _Z, o, _Z, 1.33)),
        "plane_direction": (_plane_direction_unit, (xp, jnp.asarray(_unit(np.array([-0.3, 0.2, -1.0]))), pt, nrm, eta),
                            (-_Z, jnp.asarray(_unit(np.array([0.9, 0.0, -0.1]))), o, _Z, 0.75)),
        # cylinder of radius 1, height 2 about ax; shadow: the light on the axis above
        # the top cap cannot reach the side from x
        "cylinder_side_point": (_cylinder_side_point, (xc, jnp.array([2.5, -1.0, 1.2]), o, ax, 1.0, 2.0, eta),
                                (xc, 5 * _Z, o, _Z, 1.0, 2.0, 1.5)),
        "cylinder_side_direction": (_cylinder_side_direction, (xc, jnp.asarray(_unit(np.array([-1.0, 0.3, -0.2]))), o, ax, 1.0, 2.0, eta),
                                    (xc, -_Z, o, _Z, 1.0, 2.0, 1.5)),
        "cylinder_top_direction": (_cylinder_top_direction, (xc, jnp.asarray(_unit(np.array([-0.3, 0.2, -1.0]))), o, ax, 1.0, 2.0, eta),
                                   (xc, _Z, o, _Z, 1.0, 2.0, 1.5)),
    }


GRAD_NAMES = ["sphere_point", "sphere_direction", "plane_point", "plane_direction",
              "cylinder_side_point", "cylinder_side_direction", "cylinder_top_direction"]


# the default run keeps the two 1-D solvers (the slow run covers every solver)
_SLOW_GRADS = ("sphere_direction", "plane_direction", "cylinder_side_point", "cylinder_side_direction", "cylinder_top_direction")


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW_GRADS else n for n in GRAD_NAMES])
def test_gradients_forward_and_shadow(name):
    """Forward-mode derivatives vs finite differences on a lit configuration; on one in
    shadow (same compiled program) the connection is invalid, G = 0, and every
    derivative is finite."""
    fn, args, shadow = _grad_cases(1.33)[name]
    _fd_check(fn, args, key=len(name))
    f, jacf, _ = _programs(fn, len(args))
    prim = [jnp.asarray(a, jnp.float64) for a in shadow]
    v = np.asarray(f(*prim))
    assert v[-1] == 0 and v[3] == 0 and np.all(np.isfinite(v)), (name, v)
    assert all(np.all(np.isfinite(np.asarray(J))) for J in jacf(*prim)), name


def test_gradient_reverse_sphere_point():
    """Reverse mode (jax.grad) equals the forward-mode Jacobian, lit and in shadow."""
    fn, args, shadow = _grad_cases(1.33)["sphere_point"]
    _fd_check(fn, args, key=0, reverse=True)
    _, _, gradr = _programs(fn, len(args))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in gradr(*[jnp.asarray(a, jnp.float64) for a in shadow]))


@pytest.mark.slow
@pytest.mark.parametrize("eta", [1.33, 0.8])
@pytest.mark.parametrize("name", GRAD_NAMES)
def test_gradients_forward_and_reverse(name, eta):
    fn, args, shadow = _grad_cases(eta)[name]
    _fd_check(fn, args, key=len(name) + 1, reverse=True)
    _, _, gradr = _programs(fn, len(args))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in gradr(*[jnp.asarray(a, jnp.float64) for a in shadow]))


def test_area_factor_and_render_scale():
    x = jnp.array([0.2, -0.3, 0.1])
    y = jnp.array([2.0, 1.2, -0.7])
    rows = sphere_point(*(np.broadcast_to(np.asarray(a), (NB,) + np.shape(a)) for a in (x, y, np.zeros(3), 1.0, 1.33)))
    conn = jax.tree_util.tree_map(lambda a: a[0], rows)  # the batched program
    n_y = -conn.d_out  # facing the connection
    np.testing.assert_allclose(C.area_factor(conn, n_y), conn.G, rtol=1e-12)
    tilted = _unit(np.asarray(n_y) + np.array([0.3, 0.0, 0.0]))
    np.testing.assert_allclose(C.area_factor(conn, jnp.asarray(tilted)), conn.G * np.dot(tilted, -np.asarray(conn.d_out)), rtol=1e-12)
    assert float(C.area_factor(conn, -n_y)) == 0
    np.testing.assert_allclose(C.render_scale(1.33), 1 / 1.33**2)


# -- capped cylinder -------------------------------------------------------------------
def _cylinder_configs(n, seed):
    rng = np.random.default_rng(seed)
    axis = _unit(rng.normal(size=(n, 3)))
    base = rng.normal(size=(n, 3)) * 0.3
    R = rng.uniform(0.5, 1.5, n)
    h = rng.uniform(0.5, 3.0, n)
    u = _unit(np.cross(axis, rng.normal(size=(n, 3))))
    x = base + axis * (h * rng.uniform(0.02, 0.98, n))[:, None] + u * (R * rng.uniform(0, 0.98, n))[:, None]
    far = rng.uniform(1.5, 6.0, n) * np.maximum(R, h)
    y = base + axis * (h / 2)[:, None] + _unit(rng.normal(size=(n, 3))) * far[:, None]
    eta = rng.choice(ETAS, n)
    return x, y, base, axis, R, h, eta


cylinder_point = jax.jit(jax.vmap(C.cylinder_point))


def _np_cylinder_side_entry(base, axis, R):
    def entry(o, w):
        rel = o - base
        op = rel - rel @ axis * axis
        dp = w - w @ axis * axis
        A, B, Cc = dp @ dp, op @ dp, op @ op - R * R
        t = (-B - np.sqrt(B * B - A * Cc)) / A
        q = o + t * w
        r = q - base
        return q, _unit(r - r @ axis * axis)

    return entry


def test_cylinder_point_snell_parts_and_G():
    x, y, base, axis, R, h, eta = _cylinder_configs(NB, seed=20)
    conn = cylinder_point(x, y, base, axis, R, h, eta)
    v = np.asarray(conn.valid)
    assert v[:, 0].mean() > 0.4 and v[:, 1:].any(1).mean() > 0.3
    for part in range(3):
        vp = v[:, part]
        sub = jax.tree_util.tree_map(lambda a: a[vp, part], conn)
        p = np.asarray(sub.p)
        rel = p - base[vp]
        z = np.sum(rel * axis[vp], -1)
        rad = np.linalg.norm(rel - z[:, None] * axis[vp], axis=-1)
        if part == 0:
            np.testing.assert_allclose(rad, R[vp], rtol=1e-12)
            assert np.all((z > 0) & (z < h[vp]))
            nfn = lambda p: _unit((p - base[vp]) - np.sum((p - base[vp]) * axis[vp], -1, keepdims=True) * axis[vp])
        else:
            np.testing.assert_allclose(z, 0 if part == 1 else h[vp], atol=1e-12)
            assert np.all(rad < R[vp])
            nfn = lambda p, s=(-1 if part == 1 else 1): s * axis[vp]
        _check_snell(sub, x[vp], y[vp], eta[vp], False, nfn)
    # the side's G against a finite-difference ray tube traced in numpy
    checked = 0
    for k in np.nonzero(v[:, 0] & (eta != 1))[0][:15]:
        ent = _np_cylinder_side_entry(base[k], axis[k], R[k])
        G_fd, miss = _fd_tube_G_point(y[k], np.asarray(conn.p[k, 0]), x[k], None, None, eta[k], entry=ent)
        assert miss < 1e-9
        np.testing.assert_allclose(float(conn.G[k, 0]), G_fd, rtol=1e-5)
        checked += 1
    assert checked == 15
    # eta = 1: exactly one part carries the straight line, with G = 1 / r^2
    c1 = cylinder_point(x, y, base, axis, R, h, np.ones(NB))
    assert np.all(np.asarray(c1.valid).sum(1) == 1)
    np.testing.assert_allclose(np.asarray(c1.G).sum(1), 1 / np.sum((y - x) ** 2, -1), rtol=1e-9)


def test_cylinder_side_stationarises_optical_path():
    """Where the optical path over the part of the side that y sees has an interior
    minimum (a dense grid over phi and z), the side connection is valid and there."""
    x, y, base, axis, R, h, eta = _cylinder_configs(NB, seed=21)
    conn = cylinder_point(x, y, base, axis, R, h, eta)
    checked = 0
    for k in range(40):
        u = _unit(np.cross(axis[k], [0.3, 0.5, 0.8]))
        v = np.cross(axis[k], u)
        ph = np.linspace(0, 2 * np.pi, 720, endpoint=False)[:, None]
        z = np.linspace(0, h[k], 300)[None, :]
        n = np.cos(ph)[..., None] * u + np.sin(ph)[..., None] * v
        P = base[k] + z[..., None] * axis[k] + R[k] * n
        seen = np.sum(n * (y[k] - P), -1) > 0
        L = eta[k] * np.linalg.norm(P - x[k], axis=-1) + np.linalg.norm(y[k] - P, axis=-1)
        L = np.where(seen, L, np.inf)
        i, j = np.unravel_index(np.argmin(L), L.shape)
        interior = 2 < j < 297 and all(seen[(i + di) % 720, j + dj] for di in (-3, 3) for dj in (-3, 3))
        if interior:
            assert bool(conn.valid[k, 0]), k
            assert np.linalg.norm(P[i, j] - np.asarray(conn.p[k, 0])) < 0.03 * max(R[k], h[k])
            checked += 1
    assert checked >= 10


# -- the second refracted ray near the caustic ------------------------------------------
# In the plane of the centre, x and y (y on the first axis, R = 1, eta = 1.5) this x
# is reached by two refracted rays from y: the optical path over the lit arc has a
# minimum at phi ~ 0.703 and a maximum at phi ~ 0.972 (a dense numpy scan finds them).
_TWO = dict(x=np.array([-0.8636299891441356, 0.36667485172103725, 0.0]), y=np.array([4.695672251817916, 0.0, 0.0]), eta=1.5)


def _stationary_phis(x, y, eta, n=400_001):
    al = np.arccos(1 / y[0])
    ph = np.linspace(-al, al, n)
    P = np.stack([np.cos(ph), np.sin(ph), 0 * ph], 1)
    L = eta * np.linalg.norm(P - x, axis=1) + np.linalg.norm(P - y, axis=1)
    s = np.sign(np.diff(L))
    return ph[1:-1][s[1:] != s[:-1]]


sphere_point_all = jax.jit(C.sphere_point_all)


def test_sphere_both_branches_near_the_caustic():
    x, y, eta = _TWO["x"], _TWO["y"], _TWO["eta"]
    phis = _stationary_phis(x, y, eta)
    assert len(phis) == 2
    c = np.zeros(3)
    conn = sphere_point_all(x, y, c, 1.0, eta)
    assert np.all(conn.valid)
    got = np.arctan2(np.asarray(conn.p)[:, 1], np.asarray(conn.p)[:, 0])
    np.testing.assert_allclose(np.sort(got), np.sort(phis), atol=1e-4)
    for b in range(2):
        sub = jax.tree_util.tree_map(lambda a: a[b : b + 1], conn)
        _check_snell(sub, x[None], y[None], np.array([eta]), False, lambda p: _unit(p))
        G_fd, miss = _fd_tube_G_point(y, np.asarray(conn.p[b]), x, c, 1.0, eta)
        assert miss < 1e-9
        np.testing.assert_allclose(float(conn.G[b]), G_fd, rtol=1e-5)
    # elsewhere the maximum branch is empty: a configuration with one ray
    one = sphere_point_all(np.array([0.3, -0.2, 0.1]), np.array([2.5, 1.0, -0.5]), c, 1.0, 1.33)
    assert bool(one.valid[0]) and not bool(one.valid[1]) and float(one.G[1]) == 0


@pytest.mark.slow
def test_sphere_both_branches_monte_carlo_total():
    """Rays from y over the whole cone of the sphere, refracted (numpy), counted where
    they pass within eps of x: the count estimates the sum of G over both branches."""
    x, y, eta = _TWO["x"], _TWO["y"], _TWO["eta"]
    conn = sphere_point_all(x, y, np.zeros(3), 1.0, eta)
    G_total = float(np.sum(conn.G))
    rng = np.random.default_rng(30)
    eps = 0.005
    cos_max = np.sqrt(1 - 1 / y[0] ** 2)
    omega = 2 * np.pi * (1 - cos_max)
    w0 = -_unit(y)
    a = np.array([0.0, 1.0, 0.0])
    b = np.cross(w0, a)
    hits, N = 0, 0
    for _ in range(40):
        n = 1_000_000
        cz = 1 - rng.uniform(size=n) * (1 - cos_max)
        sz = np.sqrt(1 - cz * cz)
        ph = rng.uniform(size=n) * 2 * np.pi
        w = cz[:, None] * w0 + sz[:, None] * (np.cos(ph)[:, None] * a + np.sin(ph)[:, None] * b)
        bb = np.sum(y * w, -1)  # the sphere: centre 0, radius 1
        disc = bb * bb - (y @ y - 1)
        ok = disc > 0
        w, bb, disc = w[ok], bb[ok], disc[ok]
        q = y + (-bb - np.sqrt(disc))[:, None] * w
        r = _np_refract_in(w, q, eta)
        t = np.sum((x - q) * r, -1)
        closest = q + t[:, None] * r - x
        hits += np.sum((t > 0) & (np.linalg.norm(closest, axis=-1) < eps))
        N += n
    G_mc = hits / N * omega / (np.pi * eps**2)
    assert hits > 1000
    assert abs(G_mc - G_total) < 4 * G_mc / np.sqrt(hits) + 0.02 * G_mc, (G_mc, G_total, conn.G)
