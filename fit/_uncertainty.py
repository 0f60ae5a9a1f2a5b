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
v = var_e + var_t + var_m (model error counted as if it were noise). It also reports the
spread of one-step refits over the keys, theta_k = theta - (J_k^T J_k)^-1 J_k^T r_k (the
solution a fit at key k would reach, to first order), whose covariance estimates the
part of the error due to the fit's render noise directly.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import numpy as np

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
    `fixed_key_cov`: s^2 (J_0^T J_0)^-1, the formula that ignores the render's noise."""

    keys: int
    render: float
    target: float
    model: float
    target_source: str
    spread_cov: np.ndarray
    fixed_key_cov: np.ndarray
    warnings: tuple[str, ...] = ()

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
        return out + [f"warning: {w}" for w in self.warnings]

    def as_dict(self) -> dict:
        return {"keys": self.keys, "render": self.render, "target": self.target, "model": self.model,
                "target_source": self.target_source, "spread_cov": self.spread_cov.tolist(),
                "fixed_key_cov": self.fixed_key_cov.tolist(), "warnings": list(self.warnings)}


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


def estimate(value, args: FitArgs, r0: np.ndarray, J0: np.ndarray, used: np.ndarray, masks, *, keys: int,
             target_noise: float | None) -> tuple[np.ndarray, ErrorBudget]:
    """(covariance of the log-parameters, ErrorBudget) at the solution `value`.
    `used`: the informative residuals (bool, N)."""
    N, P = J0.shape
    n_used = int(used.sum())
    fixed = fixed_key_covariance(r0, J0, n_used)
    if keys == 0:
        return fixed, ErrorBudget(0, float("nan"), float("nan"), float("nan"), "", np.zeros((P, P)), fixed)
    Rs, Js = [r0], [J0]
    for k in range(keys):
        a = eqx.tree_at(lambda x: x.keys, args, _other_keys(args.keys, k))
        r, J = residuals_and_jacobian(value, a)
        Rs.append(np.asarray(r, np.float64))
        Js.append(np.asarray(J, np.float64))
    R, Jk = np.stack(Rs), np.stack(Js)
    K1 = keys + 1
    var_e = np.var(R, axis=0, ddof=1) * used
    Jbar = Jk.mean(axis=0)
    dJ = (Jk - Jbar) * used[None, :, None]
    C = np.einsum("kip,kiq->pq", dJ, dJ) / (K1 - 1)
    Jb = Jbar * used[:, None]
    H = Jb.T @ Jb - C / K1
    Hinv, null = _psd_inverse(H)

    render_var = float(var_e.sum() / max(n_used, 1))
    shapes = [t.shape[:2] for t in args.targets]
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
    total = float((r0 * used) @ (r0 * used)) / max(n_used - P, 1)
    model_var = max(total - render_var - target_var, 0.0)
    v = var_e + v_t + np.where(used, model_var, 0.0)
    meat = Jb.T @ (v[:, None] * Jb)
    cov = Hinv @ meat @ Hinv
    if null.shape[1]:
        # a parameter with a component along an undetermined direction has infinite variance
        touched = np.nonzero(np.any(np.abs(null) > 1e-3, axis=1))[0]
        cov[touched, touched] = np.inf

    # one-step refits at the other keys
    theta = []
    for k in range(1, K1):
        d, *_ = np.linalg.lstsq(Jk[k] * used[:, None], R[k] * used, rcond=None)
        theta.append(-d)
    T = np.stack(theta)
    spread = T.T @ T / (2 * keys)

    warnings = []
    if render_var >= RENDER_NOISE_WARN * target_var:
        warnings.append(f"the fit's own render noise ({100 * np.sqrt(render_var):.2g}% of the mean per residual) is "
                        f"comparable to the target's ({100 * np.sqrt(target_var):.2g}%): the fit chases its own noise; "
                        f"raise spp / sss_samples (the standard errors include it)")
    budget = ErrorBudget(keys, render_var, target_var, model_var, source, spread, fixed, tuple(warnings))
    return cov, budget
