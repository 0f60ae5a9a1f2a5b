"""The least-squares loop of a fit: Optimistix's own search and descent (the trust region
and damped Newton step of `optimistix.LevenbergMarquardt`, or the unit step and Newton
step of `optimistix.GaussNewton`), driven one step at a time from the host, on a
Jacobian that is materialised chunk by chunk.

Why not `optimistix.least_squares`: its Gauss-Newton family linearises the residual
function with `jax.linearize`, which keeps every intermediate of the whole render (all
chunks of the `lax.map` at once) until the linear operator is applied: a 96x96 fit of
milk_sphere at 16 spp x 32 sss samples peaked near 15 GB. Here the Jacobian is
`jax.jacfwd` of the residuals: one forward-mode pass whose P tangents (one per unknown)
travel through the chunk loop with the primal, chunk by chunk, so the memory is that of
a forward render times (1 + P) per chunk plus the (N, P) matrix. The solver then sees a
`lineax.MatrixLinearOperator`, and the linear algebra and the trust-region update are
Optimistix's.

Driving the loop from the host also gives each step its record (trial loss, the loss it
is compared with, step norm, damping, accepted or not) and stopping rules the render's
noise dictates:

- **noise floor**: at an accepted point, the reduction the undamped Gauss-Newton step
  predicts, 0.5 |P_J r|^2, is below `noise_tol` s^2, where s^2 = |r|^2 / (n - P) is the
  residual variance. A move of z standard errors changes the loss by about 0.5 z^2 s^2,
  so this stops once the remaining predicted move is below sqrt(2 noise_tol) standard
  errors (0.2 for the default noise_tol = 0.02): further steps would chase the noise of
  the fixed-key render, not the target. An accepted step whose actual reduction is below
  that threshold stops the same way.
- **trust region collapsed**: a trial step below `collapse_norm` (max-norm in
  log-parameters), a trial loss identical to the current loss, a trial point already
  tried, or `max_rejections` rejected steps in a row.
- **Cauchy**: optimistix's test (every log-parameter moved by less than
  atol + rtol |y| and every residual by less than atol + rtol |r|).
- `max_steps`: not converged.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree

from ._residuals import FitArgs, residuals


@dataclasses.dataclass(frozen=True)
class StepInfo:
    """One solver step as the host saw it.

    - `stage`: index of the solve (`FitResult.stages`); `step`: 1, 2, ... within it.
    - `loss`: 0.5 |r|^2 at the trial point; `current`: at the accepted point the step
      started from (the start's loss on the first step).
    - `step_norm`: max |delta log-parameter| of the trial step.
    - `damping`: the Levenberg-Marquardt parameter lambda = 1 / (trust-region step
      size) used for the step (0 for Gauss-Newton).
    - `accepted`: whether the trial point became the current point.
    """

    stage: int
    step: int
    loss: float
    current: float
    step_norm: float
    damping: float
    accepted: bool

    def line(self) -> str:
        """The step as one line of text (what `glassmilk fit` prints)."""
        verdict = "accepted" if self.accepted else "rejected"
        return (f"  step {self.step:3d}: loss {self.loss:.6g} (from {self.current:.6g}), "
                f"step {self.step_norm:.3g}, damping {self.damping:.3g}: {verdict}")


@dataclasses.dataclass
class Outcome:
    value: dict
    success: bool
    message: str  # "" on success
    stop: str  # why the loop stopped, in words
    num_steps: int
    residual: np.ndarray
    jacobian: np.ndarray
    steps: list[StepInfo]
    start_loss: float


def flat_jacobian(jac_tree, n: int) -> jax.Array:
    """The (N, P) matrix of a `jacfwd` pytree, columns in `ravel_pytree` order."""
    return jnp.concatenate([x.reshape(n, -1) for x in jax.tree_util.tree_leaves(jac_tree)], axis=1)


@eqx.filter_jit
def residuals_and_jacobian(params, args: FitArgs):
    """(residuals (N,), Jacobian (N, P)) at `params`: one forward-mode pass
    (`jax.jacfwd`), whose tangents go through the render's chunk loop with the primal."""

    def f(p):
        r = residuals(p, args)
        return r, r

    jac, r = jax.jacfwd(f, has_aux=True)(params)
    return r, flat_jacobian(jac, r.shape[0])


@eqx.filter_jit
def _search_step(search, first, y, y_eval, f_info, f_eval, state):
    return search.step(first, y, y_eval, f_info, f_eval, state)


@eqx.filter_jit
def _descend(descent, y, f_info, state, step_size):
    state = descent.query(y, f_info, state)
    diff, result = descent.step(step_size, state)
    return state, diff, result


def _f_info(r, J):
    return optx.FunctionInfo.ResidualJac(r, lx.MatrixLinearOperator(J))


def gauss_newton_gain(r: np.ndarray, J: np.ndarray) -> float:
    """0.5 |P_J r|^2: the loss reduction the undamped Gauss-Newton step predicts."""
    if not np.all(np.isfinite(J)) or not np.any(J):
        return 0.0
    delta, *_ = np.linalg.lstsq(J, r, rcond=None)
    jr = J @ delta
    return 0.5 * float(jr @ jr)


def solve(solver, y0: dict, args: FitArgs, *, max_steps: int, rtol: float, atol: float, stage: int = 0,
          noise_tol: float = 0.02, n_informative: Callable | None = None, collapse_norm: float = 1e-7,
          max_rejections: int = 8, on_step: Callable[[StepInfo], None] | None = None) -> Outcome:
    """Minimise 0.5 |residuals(y, args)|^2 from `y0` with `solver` (an
    `optimistix.LevenbergMarquardt` or `optimistix.GaussNewton`: its `search` and
    `descent` are used). `n_informative(r, J)` gives the number of residuals that count
    for the residual variance (default: all)."""
    search, descent = solver.search, solver.descent
    y0flat, unravel = ravel_pytree(y0)
    P = y0flat.shape[0]

    def evaluate(yflat):
        r, J = residuals_and_jacobian(unravel(yflat), args)
        return r, J

    r, J = evaluate(y0flat)
    f_info = _f_info(r, J)
    y = y0flat
    search_state = search.init(y, f_info)
    descent_state = descent.init(y, f_info)
    first = jnp.array(False)  # the start is evaluated above, outside the search
    step_size = jnp.asarray(search_state.step_size) if hasattr(search_state, "step_size") else jnp.asarray(1.0)
    lm = isinstance(search, optx.ClassicalTrustRegion)

    def as_np(r, J):
        return np.asarray(r, np.float64), np.asarray(J, np.float64)

    r_np, J_np = as_np(r, J)
    loss = 0.5 * float(r_np @ r_np)
    start_loss = loss
    steps: list[StepInfo] = []
    tried: set[bytes] = set()
    rejections = 0

    def noise_floor(r_np, J_np):
        n = n_informative(r_np, J_np) if n_informative is not None else r_np.shape[0]
        s2 = float(r_np @ r_np) / max(n - P, 1)
        return noise_tol * s2

    success, message, stop = False, "", ""
    floor = noise_floor(r_np, J_np)
    if gauss_newton_gain(r_np, J_np) <= floor:
        success, stop = True, "at the start, the Gauss-Newton step predicts less than the noise floor"
    k = 0
    while not stop and k < max_steps:
        k += 1
        descent_state, diff, dres = _descend(descent, y, f_info, descent_state, step_size)
        y_eval = y + diff
        norm = float(jnp.max(jnp.abs(diff)))
        damping = float(1.0 / step_size) if lm else 0.0
        key = np.asarray(y_eval).tobytes()
        if not np.all(np.isfinite(np.asarray(y_eval))):
            message = stop = "the linear solve gave a non-finite step"
            k -= 1
            break
        if norm < collapse_norm or key in tried:
            success = True
            stop = (f"the trust region collapsed (trial step {norm:.2g} in log-parameters"
                    f"{', a point already tried' if key in tried else ''})")
            k -= 1
            break
        tried.add(key)
        r_e, J_e = evaluate(y_eval)
        f_eval = _f_info(r_e, J_e)
        step_size, accept, _, search_state = _search_step(search, first, y, y_eval, f_info, f_eval, search_state)
        re_np, Je_np = as_np(r_e, J_e)
        loss_e = 0.5 * float(re_np @ re_np)
        accept = bool(accept) and np.isfinite(loss_e)
        info = StepInfo(stage, k, loss_e, loss, norm, damping, accept)
        steps.append(info)
        if on_step is not None:
            on_step(info)
        if loss_e == loss:
            success = True
            stop = "the trust region collapsed (a trial loss identical to the current one)"
            if accept:
                y, f_info, r_np, J_np = y_eval, f_eval, re_np, Je_np
            break
        if not accept:
            rejections += 1
            if rejections >= max_rejections:
                success = True
                stop = f"the trust region collapsed ({rejections} rejected steps in a row)"
                break
            continue
        rejections = 0
        dy = np.asarray(y_eval - y)
        dr = re_np - r_np
        reduction = loss - loss_e
        y, f_info, r_np, J_np, loss = y_eval, f_eval, re_np, Je_np, loss_e
        floor = noise_floor(r_np, J_np)
        yv = np.asarray(y)
        if np.all(np.abs(dy) <= atol + rtol * np.abs(yv)) and np.all(np.abs(dr) <= atol + rtol * np.abs(r_np)):
            success, stop = True, "Cauchy: neither the parameters nor the residuals moved beyond rtol/atol"
        elif reduction <= floor:
            success, stop = True, (f"noise floor: the step reduced the loss by {reduction:.3g}, less than "
                                   f"{noise_tol:g} x the residual variance ({floor:.3g})")
        elif gauss_newton_gain(r_np, J_np) <= floor:
            success, stop = True, (f"noise floor: the Gauss-Newton step predicts a reduction below "
                                   f"{noise_tol:g} x the residual variance ({floor:.3g})")
    if not stop:
        message = stop = "the maximum number of steps was reached"
    if stop.startswith("the trust region collapsed") and gauss_newton_gain(r_np, J_np) > 50 * floor:
        # it stopped far from where the local model says the minimum is
        success = False
        message = stop + "; the Gauss-Newton model still predicts a reduction well above the noise floor"
    return Outcome(unravel(y), success, "" if success else message, stop, len(steps), r_np, J_np, steps, start_loss)
