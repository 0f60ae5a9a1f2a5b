"""Standard errors that include the fit's own Monte Carlo error.

A fit minimises |r_0(theta)|^2 with r_0 the residuals of a fixed-key render. Its error
has three sources: the target's noise, the noise of the fit's own render (one fixed key:
it moves the minimum as much as target noise of the same size would), and model error.
The Gauss-Newton formula s^2 (J_0^T J_0)^-1 with the fixed-key Jacobian J_0 misses that
J_0 carries Monte Carlo noise of its own: E[J_0^T J_0] = J^T J + sum_i Cov(J_0,i), so
in directions the image barely constrains the noise of J_0 passes for information and
the standard errors come out too small.

`estimate` re-evaluates the residuals and the Jacobian at the solution with K other keys
(`jacobian_keys`), and from the K + 1 evaluations computes

- the render's noise per residual, var_e(i) (sample variance over the keys);
- the mean Jacobian Jbar and the Hessian with the Jacobian noise removed,
  H = Jbar^T Jbar - C / (K + 1), C = sum_i Cov_k(J_k,i) (clipped to be positive
  semi-definite: a direction whose Jacobian is noise only gets an infinite error);
- the target's noise: given (`target_noise`, per pixel, as a fraction of the target's
  mean over the mask), or estimated from the mean residual over the keys by neighbour
  differences (model error is smooth and cancels in a difference of adjacent pixels,
  noise does not), less the render noise left in that mean; it is taken to follow the
  render noise's pattern over the image (exact for a Monte Carlo target);
- model error: what remains of the mean squared residual, mean(r_0^2) - var_e - var_t;

and the covariance as a sandwich, H^-1 Jbar^T diag(v) Jbar H^-1 with
v = var_e / (K + 1) + var_t + var_m (model error counted as if it were noise).

The estimate it reports is not the fixed-key minimiser itself. The fixed-key loss has
E|r_0(theta)|^2 = |f(theta) - t|^2 + sum_i Var f_0,i(theta): the render's own variance
depends on theta, so the minimiser is pulled towards coefficients whose render is less
noisy (a bias, not noise; at 16 spp x 32 sss on milk_sphere it put blue's sigma_a about
2 standard errors low in nearly every seed). With the K + 1 keys the estimating
equation is decorrelated: the gradient g = mean over ordered pairs k != l of
J_k^T r_l has E[g] = J^T (f - t) exactly (the keys are independent, so the Jacobian's
noise and the residual's do not correlate), and the loss mean_{k != l} r_k . r_l / 2 is
unbiased for |f - t|^2 / 2 plus a constant. `estimate` takes Gauss-Newton steps
theta <- theta - H^-1 g from the fixed-key solution, re-evaluating the K + 1 keys after
a step larger than `step_tol` standard errors (at most `rounds` evaluations; a step
that does not lower the decorrelated loss is not taken). The root averages the render
over K + 1 keys, hence var_e / (K + 1) in the sandwich; the noise of Jbar in the meat
stands in for the Jacobian-noise x residual-noise terms of g. A target rendered with
the fit's own key shares its noise (the median squared residual there is below a tenth
of the other keys'):
then the fixed-key minimum is kept (`ErrorBudget.shared_key`). The fixed-key value and
its own errors (render noise at full variance) stay in the budget
(`fixed_key_value`, `fixed_key_sandwich_cov`) for comparison.

It also reports the spread of one-step refits over the keys,
theta_k = theta - (J_k^T J_k)^-1 J_k^T r_k (the solution a fit at key k would reach, to
first order), whose covariance estimates the part of the error due to one render's
noise directly.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._lm import residuals_and_jacobian
from ._residuals import FitArgs

RENDER_NOISE_WARN = 0.5
"""Warn when the render's noise variance per residual is at least this fraction of the
target's."""


@dataclasses.dataclass(frozen=True)
class ErrorBudget:
    """Where the residual of a fit comes from and what the standard errors include.

    Variances are means per informative residual, in the residuals' relative units
    ((model - target) / mean(target)): `render` (one render of the fit's setting),
    `target`, `model` (residual structure: what is neither). `target_source` is
    "given" or "estimated". `keys`: how many keys besides the fit's evaluated the
    Jacobian (0: the fixed-key formula, noise of the fit's render ignored).
    `spread_cov`: covariance of the one-step refits over those keys (log-parameters);
    `fixed_key_cov`: s^2 (J_0^T J_0)^-1, the formula that ignores the render's noise.
    `fixed_key_value`: the fixed-key fit's log-parameters (flat, `ravel_pytree` order)
    before the decorrelated steps, `fixed_key_sandwich_cov` their sandwich covariance;
    `decorrelated`: per evaluation (decorrelated loss, largest step in standard errors;
    nan: not taken); empty when the fixed-key value is reported. `shared_key`: the
    target shares the noise of the fit's key (its residual there is below
    `SHARED_KEY_RATIO` of the others', medians), so the fixed-key minimum is kept."""

    keys: int
    render: float
    target: float
    model: float
    target_source: str
    spread_cov: np.ndarray
    fixed_key_cov: np.ndarray
    warnings: tuple[str, ...] = ()
    fixed_key_value: np.ndarray | None = None
    fixed_key_sandwich_cov: np.ndarray | None = None
    decorrelated: tuple[tuple[float, float], ...] = ()
    shared_key: bool = False

    def fractions(self) -> tuple[float, float, float]:
        tot = self.render + self.target + self.model
        if not tot > 0:
            return (0.0, 0.0, 0.0)
        return self.render / tot, self.target / tot, self.model / tot

    def lines(self) -> list[str]:
        if self.keys == 0:
            return ["standard errors: fixed-key Gauss-Newton formula (jacobian_keys=0): they ignore the fit's "
                    "own render noise"]
        fr, ft, fm = self.fractions()
        out = [f"error budget (mean squared residual, relative units): render noise {self.render:.3g} ({100 * fr:.0f}%), "
               f"target noise {self.target:.3g} ({100 * ft:.0f}%, {self.target_source}), model error "
               f"{self.model:.3g} ({100 * fm:.0f}%); standard errors from {self.keys + 1} keys (Jacobian noise removed, "
               f"sandwich with all three)"]
        if self.decorrelated:
            steps = ", ".join(f"{z:.2g}" for _, z in self.decorrelated)
            out.append(f"estimate: root of the fit's equation decorrelated over the {self.keys + 1} keys (the "
                       f"fixed-key minimum is biased by the render's own variance); steps in standard errors: {steps}")
        elif self.shared_key:
            out.append("estimate: the fixed-key minimum (the target shares the noise of the fit's key: its residual "
                       "there is far below the other keys')")
        return out + [f"warning: {w}" for w in self.warnings]

    def as_dict(self) -> dict:
        return {"keys": self.keys, "render": self.render, "target": self.target, "model": self.model,
                "target_source": self.target_source, "spread_cov": self.spread_cov.tolist(),
                "fixed_key_cov": self.fixed_key_cov.tolist(), "warnings": list(self.warnings),
                "fixed_key_value": None if self.fixed_key_value is None else self.fixed_key_value.tolist(),
                "fixed_key_sandwich_cov": None if self.fixed_key_sandwich_cov is None
                else self.fixed_key_sandwich_cov.tolist(),
                "decorrelated": [list(t) for t in self.decorrelated], "shared_key": self.shared_key}


def fixed_key_covariance(r: np.ndarray, J: np.ndarray, n_used: int) -> np.ndarray:
    P = J.shape[1]
    s2 = float(r @ r) / max(n_used - P, 1)
    return s2 * np.linalg.pinv(J.T @ J)


def _other_keys(keys, k: int):
    return tuple(jax.random.fold_in(key, 7919 + k) for key in keys)


def _psd_inverse(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pseudo-inverse of the symmetric H on its positive eigen-space, eigenvectors of
    the rest): eigenvalues at or below 1e-12 of the largest are directions the data do
    not determine (their variance is infinite)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    top = max(float(w.max()), 0.0)
    good = w > 1e-12 * top if top > 0 else np.zeros_like(w, bool)
    inv = (V[:, good] / w[good]) @ V[:, good].T
    return inv, V[:, ~good]


def _white_variance(rbar: np.ndarray, shapes, masks, used: np.ndarray) -> tuple[float, int]:
    """Mean over adjacent informative pixel pairs of (d^2 / 2), d the difference of
    `rbar` between horizontal and vertical neighbours, and the number of pairs."""
    tot, n, off = 0.0, 0, 0
    for (h, w), m in zip(shapes, masks):
        size = h * w * 3
        img = rbar[off:off + size].reshape(h, w, 3)
        ok = (used[off:off + size].reshape(h, w, 3)) & m[..., None]
        off += size
        for a, b, oa, ob in ((img[:, 1:], img[:, :-1], ok[:, 1:], ok[:, :-1]), (img[1:], img[:-1], ok[1:], ok[:-1])):
            both = oa & ob
            d = (a - b)[both]
            tot += 0.5 * float(d @ d)
            n += int(both.sum())
    return (tot / n if n else 0.0), n


def _evaluate(value, args: FitArgs, keys: int, r0=None, J0=None) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (K + 1, N) and Jacobians (K + 1, N, P) at `value`: the fit's key (or the
    given r0, J0) and `keys` other keys."""
    if r0 is None:
        r, J = residuals_and_jacobian(value, args)
        r0, J0 = np.asarray(r, np.float64), np.asarray(J, np.float64)
    Rs, Js = [r0], [J0]
    for k in range(keys):
        a = eqx.tree_at(lambda x: x.keys, args, _other_keys(args.keys, k))
        r, J = residuals_and_jacobian(value, a)
        Rs.append(np.asarray(r, np.float64))
        Js.append(np.asarray(J, np.float64))
    return np.stack(Rs), np.stack(Js)


@dataclasses.dataclass
class _Moments:
    var_e: np.ndarray  # render variance per residual (sample variance over the keys)
    Jb: np.ndarray  # mean Jacobian, masked
    H: np.ndarray  # Jb^T Jb less the Jacobian noise
    g: np.ndarray  # decorrelated gradient: mean over pairs k != l of J_k^T r_l
    loss: float  # decorrelated loss: mean over pairs k != l of r_k . r_l / 2


def _moments(R: np.ndarray, Jk: np.ndarray, used: np.ndarray) -> _Moments:
    K1 = R.shape[0]
    Ru = R * used
    Ju = Jk * used[None, :, None]
    var_e = np.var(R, axis=0, ddof=1) * used
    Jb = Ju.mean(axis=0)
    dJ = Ju - Jb
    C = np.einsum("kip,kiq->pq", dJ, dJ) / (K1 - 1)
    H = Jb.T @ Jb - C / K1
    rs = Ru.sum(axis=0)
    pairs = K1 * (K1 - 1)
    g = (K1 * Jb.T @ rs - np.einsum("kip,ki->p", Ju, Ru)) / pairs
    loss = 0.5 * (float(rs @ rs) - float(np.sum(Ru * Ru))) / pairs
    return _Moments(var_e, Jb, H, g, loss)


def _sandwich(m: _Moments, Hinv, null, R, used, masks, shapes, n_used, P, target_noise, render_scale):
    """(covariance, render_var, target_var, model_var, source) with the render's noise
    entering the estimate at `render_scale` x its variance per render."""
    K1 = R.shape[0]
    var_e = m.var_e
    render_var = float(var_e.sum() / max(n_used, 1))
    if target_noise is not None:
        target_var = float(target_noise) ** 2
        v_t = np.where(used, target_var, 0.0)
        source = "given"
    else:
        rbar = R.mean(axis=0)
        white, _ = _white_variance(rbar, shapes, masks, used)
        target_var = max(white - render_var / K1, 0.0)
        v_t = var_e * (target_var / render_var) if render_var > 0 else np.where(used, target_var, 0.0)
        source = "estimated from the residual's pixel-to-pixel noise"
    r0 = R[0] * used
    total = float(r0 @ r0) / max(n_used - P, 1)
    model_var = max(total - render_var - target_var, 0.0)
    v = render_scale * var_e + v_t + np.where(used, model_var, 0.0)
    meat = m.Jb.T @ (v[:, None] * m.Jb)
    cov = Hinv @ meat @ Hinv
    if null.shape[1]:
        # a parameter with a component along an undetermined direction has infinite variance
        touched = np.nonzero(np.any(np.abs(null) > 1e-3, axis=1))[0]
        cov[touched, touched] = np.inf
    return cov, render_var, target_var, model_var, source


ROUNDS = 4
"""Evaluations at the K + 1 keys spent on the decorrelated steps, at most (the first is
the one at the fixed-key solution that the standard errors need anyway)."""


def reserved_evaluations(keys: int) -> int:
    """Residual-and-Jacobian evaluations the time budget keeps for `estimate` with `keys`
    other keys: `keys` at the fixed-key solution, then one decorrelated round at all
    `keys` + 1 (the measured 32x32 case of docs/fitting.md took one round; a second and
    third, when the first step is large, are not reserved)."""
    return keys + (keys + 1 if keys > 0 and ROUNDS > 1 else 0)


SHARED_KEY_RATIO = 0.1
"""The target is taken to share the noise of the fit's key when the median squared
residual at that key is below this fraction of the other keys' (for an independent
target the two differ by the few degrees of freedom fitted; for a target rendered with
the fit's key and samples it is ~0)."""

MAX_LOG_STEP = 0.5
"""The largest move of one decorrelated Gauss-Newton step, in any log-parameter."""


def estimate(value, args: FitArgs, r0: np.ndarray, J0: np.ndarray, used: np.ndarray, masks, *, keys: int,
             target_noise: float | None, rounds: int | None = None, step_tol: float = 0.2):
    """(value, covariance of the log-parameters, ErrorBudget) at the solution `value` of
    the fixed-key fit. `used`: the informative residuals (bool, N).

    With `keys` > 0 the value returned is the root of the decorrelated estimating
    equation over the fit's key and the `keys` others (module docstring), reached by
    Gauss-Newton steps from `value`, each from the residuals and Jacobians at all keys:
    at most `rounds` (default `ROUNDS`) evaluations at `keys` + 1 keys (the first at `value`, whose fit-key
    residual and Jacobian are r0, J0); the last step, once below `step_tol` standard
    errors in every coordinate or when the rounds are spent, is taken without another
    evaluation. `rounds` = 0 keeps the fixed-key value (the old estimator)."""
    N, P = J0.shape
    rounds = ROUNDS if rounds is None else rounds
    n_used = int(used.sum())
    fixed = fixed_key_covariance(r0, J0, n_used)
    flat0, unravel = ravel_pytree(value)
    flat0 = np.asarray(flat0, np.float64)
    if keys == 0:
        return value, fixed, ErrorBudget(0, float("nan"), float("nan"), float("nan"), "", np.zeros((P, P)), fixed)
    shapes = [t.shape[:2] for t in args.targets]
    K1 = keys + 1
    dtype = np.asarray(ravel_pytree(value)[0]).dtype

    def as_tree(flat):
        return unravel(jnp.asarray(flat, dtype))

    R, Jk = _evaluate(value, args, keys, r0, J0)
    m = _moments(R, Jk, used)
    Hinv, null = _psd_inverse(m.H)
    # the fixed-key fit's own standard errors: its render noise enters at full variance
    cov0 = _sandwich(m, Hinv, null, R, used, masks, shapes, n_used, P, target_noise, 1.0)[0]
    # a target that shares the noise of the fit's key (rendered with it: an inverse crime
    # with common random numbers) fits that key far better than any other; the
    # decorrelation assumes the target independent of every key, so keep the fixed-key minimum
    # (medians: a few fireflies at one key must not pass for a better fit at the others)
    r2 = (R[:, used] ** 2) if used.any() else np.zeros((K1, 1))
    shared = bool(np.median(r2[0]) < SHARED_KEY_RATIO * np.median(r2[1:]))
    if shared:
        rounds = 0
    flat, trail = flat0, []
    cov, render_var, target_var, model_var, source = _sandwich(m, Hinv, null, R, used, masks, shapes, n_used, P,
                                                               target_noise, 1.0 / K1 if rounds else 1.0)
    while rounds > 0:
        d = -(Hinv @ m.g)
        if not np.all(np.isfinite(d)):
            trail.append((m.loss, float("nan")))
            break
        big = float(np.max(np.abs(d)))
        if big > MAX_LOG_STEP:
            d = d * (MAX_LOG_STEP / big)
        se = np.sqrt(np.maximum(np.diag(cov), 0))
        ok = np.isfinite(se) & (se > 0)
        z = float(np.max(np.where(ok, np.abs(d) / np.where(ok, se, 1), 0)))
        trail.append((m.loss, z))
        if z <= step_tol or len(trail) >= rounds:
            flat = flat + d  # small, or no rounds left: taken on the local model
            break
        R_new, Jk_new = _evaluate(as_tree(flat + d), args, keys)
        m_new = _moments(R_new, Jk_new, used)
        if not m_new.loss < m.loss:
            trail.append((m_new.loss, float("nan")))  # the step did not reduce the decorrelated loss: not taken
            break
        flat, R, Jk, m = flat + d, R_new, Jk_new, m_new
        Hinv, null = _psd_inverse(m.H)
        cov, render_var, target_var, model_var, source = _sandwich(m, Hinv, null, R, used, masks, shapes, n_used, P,
                                                                   target_noise, 1.0 / K1)

    if flat is flat0:
        cov = cov0  # no step taken: the fixed-key value, whose render noise enters at full variance

    # one-step refits at the other keys
    theta = []
    for k in range(1, K1):
        d, *_ = np.linalg.lstsq(Jk[k] * used[:, None], R[k] * used, rcond=None)
        theta.append(-d)
    T = np.stack(theta)
    spread = T.T @ T / (2 * keys)

    warnings = []
    if render_var >= RENDER_NOISE_WARN * target_var:
        theirs = (f"comparable to the target's ({100 * np.sqrt(target_var):.2g}%)" if target_var > 0 else
                  "above the target's, which is not resolved next to it (estimated 0; the residual left is "
                  "counted as model error)")
        warnings.append(f"the fit's own render noise ({100 * np.sqrt(render_var):.2g}% of the mean per residual) is "
                        f"{theirs}: the fit chases its own noise; "
                        f"raise spp / sss_samples (the standard errors include it)")
    budget = ErrorBudget(keys, render_var, target_var, model_var, source, spread, fixed, tuple(warnings),
                         fixed_key_value=flat0, fixed_key_sandwich_cov=cov0, decorrelated=tuple(trail),
                         shared_key=shared)
    return (value if flat is flat0 else as_tree(flat)), cov, budget
