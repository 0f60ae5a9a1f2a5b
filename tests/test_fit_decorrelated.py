"""The decorrelated estimating equation of `fit._uncertainty` on a closed-form toy (no
render): residuals whose Monte Carlo noise grows with the unknown, so that the fixed-key
least-squares minimum is biased towards the less noisy values, while the root of the
equation decorrelated over keys is not.

    r_k,i(theta) = theta + s theta^2 eps_k,i - t_i,   t_i = theta* + eta_i

E|r_0|^2 = sum_i (theta - t_i)^2 + N s^2 theta^4: its minimum lies below theta*
(for s = 0.3, theta* = 1: near 0.86). The pair mean of J_k^T r_l (k != l) has
expectation sum_i (theta - t_i): its root is theta* up to noise.
"""

from __future__ import annotations

import numpy as np

from fit._uncertainty import _moments

N, K1, S, TRUE, ETA = 40, 5, 0.3, 1.0, 0.05


def _residuals(theta, eps, t):
    R = theta + S * theta ** 2 * eps - t  # (K1, N)
    J = (1 + 2 * S * theta * eps)[..., None]  # (K1, N, 1)
    return R, J


def test_moments_are_the_pair_means():
    """g, H and the loss equal the explicit means over ordered pairs k != l of
    J_k^T r_l, J_k^T J_l and r_k . r_l / 2 (masked residuals excluded)."""
    rng = np.random.default_rng(0)
    R = rng.normal(size=(4, 30))
    J = rng.normal(size=(4, 30, 3))
    used = rng.random(30) > 0.2
    m = _moments(R, J, used)
    pairs = [(k, l) for k in range(4) for l in range(4) if k != l]
    Ru, Ju = R * used, J * used[None, :, None]
    np.testing.assert_allclose(m.g, np.mean([Ju[k].T @ Ru[l] for k, l in pairs], axis=0), rtol=1e-12)
    np.testing.assert_allclose(m.H, np.mean([Ju[k].T @ Ju[l] for k, l in pairs], axis=0), rtol=1e-12)
    np.testing.assert_allclose(m.loss, np.mean([0.5 * Ru[k] @ Ru[l] for k, l in pairs]), rtol=1e-12)


def test_the_decorrelated_root_is_unbiased_where_the_fixed_key_minimum_is_not():
    """Over 300 toy trials the fixed-key minimum lies below the truth by many of its
    standard errors of the mean, the decorrelated root within 4 of them."""
    rng = np.random.default_rng(1)
    fixed, root = [], []
    grid = np.linspace(0.5, 1.5, 2001)
    for _ in range(300):
        t = TRUE + ETA * rng.normal(size=N)
        eps = rng.normal(size=(K1, N))
        loss0 = np.sum((grid[:, None] + S * grid[:, None] ** 2 * eps[0] - t) ** 2, axis=1)
        fixed.append(grid[int(np.argmin(loss0))])
        theta = fixed[-1]
        for _ in range(10):  # Gauss-Newton on the decorrelated equation, as fit._uncertainty.estimate steps
            m = _moments(*_residuals(theta, eps, t), np.ones(N, bool))
            theta = theta - float(m.g[0] / m.H[0, 0])
        root.append(theta)
    fixed, root = np.array(fixed), np.array(root)
    sem_f, sem_r = fixed.std(ddof=1) / np.sqrt(fixed.size), root.std(ddof=1) / np.sqrt(root.size)
    assert TRUE - fixed.mean() > 10 * sem_f, (fixed.mean(), sem_f)
    assert abs(root.mean() - TRUE) < 4 * sem_r, (root.mean(), sem_r)


def test_the_budget_reserves_the_evaluations_of_one_decorrelated_round(monkeypatch):
    """`fit._uncertainty.estimate` on the toy (its residuals in place of renders): from the
    fixed-key minimum the first decorrelated step is large (the fixed-key bias, about 0.14
    of theta), so it evaluates the other keys at the solution and all keys once more
    before the next step falls below the stopping size; that count is what the fitter's
    time budget keeps back for the standard errors (`reserved_evaluations`). An
    evaluation is one render's residuals and Jacobian at one key."""
    import types

    import jax.numpy as jnp

    from fit import _uncertainty as U

    rng = np.random.default_rng(3)
    h, w = 4, N // 12  # N residuals as an h x w RGB image
    t = TRUE + ETA * rng.normal(size=N)
    eps = rng.normal(size=(K1, N))
    evaluations = []

    def fake_evaluate(value, args, keys, r0=None, J0=None):
        R, J = _residuals(float(np.asarray(value)[0]), eps[:keys + 1], t)
        evaluations.append(keys + (r0 is None))
        if r0 is not None:
            R, J = R.copy(), J.copy()
            R[0], J[0] = r0, J0
        return R, J

    monkeypatch.setattr(U, "_evaluate", fake_evaluate)
    grid = np.linspace(0.5, 1.5, 2001)
    theta0 = float(grid[np.argmin(np.sum((grid[:, None] + S * grid[:, None] ** 2 * eps[0] - t) ** 2, axis=1))])
    R0, J0 = _residuals(theta0, eps[:1], t)
    args = types.SimpleNamespace(targets=[np.zeros((h, w, 3))])
    used = np.ones(N, bool)
    value, cov, budget = U.estimate(jnp.asarray([theta0]), args, R0[0], J0[0], used, [np.ones((h, w), bool)],
                                    keys=K1 - 1, target_noise=None)
    assert float(np.asarray(value)[0]) > theta0 + 0.05  # the step was taken (the fixed-key bias removed)
    assert len(evaluations) == 2  # at the solution, then one round
    assert sum(evaluations) == U.reserved_evaluations(K1 - 1) == 2 * (K1 - 1) + 1
