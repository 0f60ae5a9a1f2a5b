"""The fitter chooses its sampling: camera samples per pixel raised per stage until the
render's noise is a set fraction of the target's, within a time budget.

A fixed-key fit chases the noise of its own render: the render's noise moves the minimum
as target noise of the same size would, and because the render's variance depends on the
coefficients it also biases the fit (docs/fitting.md, "Standard errors"). So, unless the
user set the sampling for the fit (`sampling="scene"`; on the command line `--spp`,
`--sss-samples`, a `--schedule` stage's SPP/SSS or a `--models` rung's :SPP), the fit

1. solves a first stage at the scene's samples (coarse in samples; a `schedule` adds
   coarse stages in resolution, the first of them at the scene's samples);
2. at that stage's solution measures, with `MEASURE_KEYS` (4) more keys, the render's
   noise variance per residual v_e and the target's v_t (`measure_noise`, through
   `fit._uncertainty`'s neighbour-difference estimator, which lives there only), or
   takes v_t from `target_noise`;
3. for each later stage predicts v_e(spp) = v_e(spp0) spp0 / spp (camera samples are
   independent: exact in expectation) and v_t(k) = v_t(k0) k0^2 / k^2 (a target's noise
   is independent per pixel, so a k x k block average divides its variance by k^2; the
   render's noise per pixel at a given spp is taken not to depend on the resolution),
   and chooses the smallest spp0 x 2^i with sqrt(v_e / v_t) <= `render_noise` (0.5 for
   the last stage, twice that for intermediate ones), the scene's spp when the target's
   noise is not measurably above 0 (`target_noise_detected`: a noise-free target, or
   one too small to tell; give `target_noise` then), capped by what the budget left
   allows (one evaluation of residuals and Jacobian is taken to cost
   t0 (spp / spp0) (k0 / k)^2, t0 measured; a solve about as many evaluations as the
   first stage took, with the re-freezing rounds and the standard errors' keys on top)
   and by `MAX_FACTOR` x spp0;
4. reports per solve: spp, sss_samples, render noise / target noise (predicted, and
   measured at the solution by the standard errors' keys for the last), time spent and
   the budget.

sss_samples are held at the scene's: more camera samples reduce every part of the
render's variance as 1 / spp, more BSSRDF probes only the BSSRDF part, by an amount that
two renders at one setting do not tell.

The budget (seconds of wall time from the start of the fit, compilation included) also
stops the fit: a solve's steps are capped by the time left (less the standard errors'
evaluations), and re-freezing rounds or stages that no longer fit are skipped, each
said in the report.
"""

from __future__ import annotations

import dataclasses
import math

from ._errors import FitError

RENDER_NOISE = 0.5
"""Default goal: the render's noise (standard deviation per residual) at most this
fraction of the target's in the last stage."""

AUTO_BUDGET = 600.0
"""Default budget in seconds of a fit that chooses its sampling (None: no limit)."""

MAX_FACTOR = 64
"""At most this many times the scene's samples per pixel."""

MODES = ("auto", "scene")


def check_options(sampling, budget, render_noise) -> None:
    """FitError for a bad `sampling`, `budget` or `render_noise` (plain Python)."""
    if sampling not in MODES:
        raise FitError(f"sampling must be 'auto' (the fitter chooses spp per stage) or 'scene' (the scene's and "
                       f"the schedule's settings), got {sampling!r}")
    if budget is not None and not (isinstance(budget, (int, float)) and not isinstance(budget, bool)
                                   and math.isfinite(budget) and budget > 0):
        raise FitError(f"budget must be a positive number of seconds, got {budget!r}")
    if not (isinstance(render_noise, (int, float)) and not isinstance(render_noise, bool)
            and math.isfinite(render_noise) and render_noise > 0):
        raise FitError(f"render_noise must be a positive fraction (the render's noise over the target's, e.g. 0.5), "
                       f"got {render_noise!r}")


@dataclasses.dataclass(frozen=True)
class Choice:
    """What `choose_spp` decided: `spp`, the predicted render noise / target noise
    `ratio`, the predicted time of the solve(s) `time_s`, and `limit`: "" (the goal is
    met), "budget" or "cap" (the goal needs more than the budget or `MAX_FACTOR` allow)."""

    spp: int
    ratio: float
    time_s: float
    limit: str = ""
    needed_spp: float = float("nan")  # spp the goal needs (inf: a noise-free target)


def predicted_ratio(render_var: float, target_var: float, spp0: int, spp: int) -> float:
    """sqrt(v_e(spp) / v_t) with v_e(spp) = v_e(spp0) spp0 / spp."""
    if not target_var > 0:
        return math.inf if render_var > 0 else 0.0
    return math.sqrt(render_var * spp0 / spp / target_var)


def choose_spp(spp0: int, render_var: float, target_var: float, goal: float, eval_s: float, n_evals: float,
               time_left: float | None, max_factor: int = MAX_FACTOR) -> Choice:
    """The smallest spp0 x 2^i (i >= 0) whose predicted render noise / target noise
    (`predicted_ratio`) is at most `goal`, capped by `max_factor` x spp0 and by
    `time_left` (None: no limit) at `n_evals` evaluations of `eval_s` (spp / spp0)
    seconds each; never below spp0. `render_var`, `target_var`: variances per residual
    at spp0 and at the stage's resolution."""
    if not (isinstance(spp0, int) and spp0 >= 1):
        raise FitError(f"spp0 must be a positive integer, got {spp0!r}")
    for name, v in (("render_var", render_var), ("target_var", target_var)):
        if not (math.isfinite(v) and v >= 0):
            raise FitError(f"{name} must be a finite variance >= 0, got {v!r}")
    if not goal > 0:
        raise FitError(f"the render-noise goal must be > 0, got {goal!r}")
    if target_var > 0:
        needed = spp0 * render_var / (goal * goal * target_var)
    else:
        needed = math.inf if render_var > 0 else spp0
    limit = ""
    spp = spp0
    while spp < needed and spp < max_factor * spp0:
        spp *= 2
    if spp < needed:
        limit = "cap"
    if time_left is not None:
        while spp > spp0 and eval_s * n_evals * spp / spp0 > time_left:
            spp //= 2
            limit = "budget"
    return Choice(spp, predicted_ratio(render_var, target_var, spp0, spp), eval_s * n_evals * spp / spp0, limit,
                  needed)


CLIP = 20.0
"""Residuals are clipped at this many robust standard deviations of the render's noise
about their median over the keys before the noise is measured (`noise_from_keys`)."""

MEASURE_KEYS = 4
"""Other keys at which the first solve's solution is evaluated to measure the noise."""


def target_noise_detected(target_var: float, render_var: float, n: int, keys: int = MEASURE_KEYS + 1,
                          k: float = 3.0) -> bool:
    """Whether the neighbour-difference estimate of the target's variance (`target_var`
    = w - render_var / keys, w the mean of d^2 / 2 over neighbour differences d of the
    residual averaged over `keys` keys, whose render variance per residual is
    `render_var`, over `n` residuals) lies more than `k` of its standard errors above 0.
    For Gaussian noise w has standard error w sqrt(2 / n) and the render variance from
    `keys` keys render_var sqrt(2 / (n (keys - 1)))."""
    if not (n > 0 and keys >= 2 and math.isfinite(target_var) and math.isfinite(render_var)):
        return False
    w = target_var + render_var / keys
    se = math.sqrt(2.0 / n) * math.sqrt(w * w + (render_var / keys) ** 2 / (keys - 1))
    return target_var > k * se


@dataclasses.dataclass
class SolveRow:
    """One solve as the report shows it."""

    solve: int
    downsample: int
    spp: int
    sss_samples: int
    ratio: float  # render noise / target noise (std per residual)
    ratio_source: str  # "measured" or "predicted" (or "" when unknown)
    time_s: float
    elapsed_s: float  # since the start of the fit, at the end of the solve
    chosen: bool  # spp chosen by the fitter (False: the scene's / the schedule's)


@dataclasses.dataclass
class SamplingReport:
    """How the fit's sampling was set and what it cost, against the budget
    (`FitResult.sampling`)."""

    mode: str  # "auto" or "scene"
    why: str
    goal: float
    budget: float | None
    target_noise: float = float("nan")  # std per residual, relative to the target's mean, at full resolution
    target_source: str = ""
    rows: list = dataclasses.field(default_factory=list)
    notes: list = dataclasses.field(default_factory=list)
    total_s: float = float("nan")
    predicted: dict = dataclasses.field(default_factory=dict)  # stage index -> predicted ratio

    def lines(self) -> list[str]:
        budget = f"budget {self.budget:.0f} s" if self.budget is not None else "no time budget"
        if self.mode == "auto":
            head = (f"sampling chosen by the fitter ({self.why}): goal render noise <= {self.goal:g} x target noise "
                    f"in the last stage, {budget}")
            if self.target_noise == self.target_noise:
                head += f"; target noise {100 * self.target_noise:.3g}% per residual ({self.target_source})"
        else:
            head = f"sampling as set ({self.why}), {budget}"
        out = [head]
        for r in self.rows:
            ratio = f"{r.ratio:.2f} ({r.ratio_source})" if r.ratio == r.ratio and r.ratio_source else "-"
            of = f" / {self.budget:.0f} s" if self.budget is not None else ""
            out.append(f"  solve {r.solve}: 1/{r.downsample} res, {r.spp} spp{' (chosen)' if r.chosen else ''} x "
                       f"{r.sss_samples} sss, render noise / target noise {ratio}, {r.time_s:.1f} s, "
                       f"{r.elapsed_s:.0f} s spent{of}")
        out += [f"  {n}" for n in self.notes]
        return out

    def as_dict(self) -> dict:
        return {"mode": self.mode, "why": self.why, "goal": self.goal, "budget": self.budget,
                "target_noise": self.target_noise, "target_source": self.target_source,
                "solves": [dataclasses.asdict(r) for r in self.rows], "notes": list(self.notes),
                "predicted": {str(k): v for k, v in self.predicted.items()},
                "total_s": self.total_s}


def measure_noise(value, args, r0, used, masks, keys: int = MEASURE_KEYS):
    """(render variance per residual at the fit's setting, target variance per residual,
    number of informative residuals, seconds per evaluation) at `value`, from the fit's
    residuals `r0` and those at `keys` other keys (`fit._uncertainty`'s keys and its
    neighbour-difference estimator `_white_variance`, the one place it lives).

    The target's variance is the neighbour-difference variance of the mean residual less
    the render noise left in it, that noise measured over the same neighbour pairs: the
    spread of each key's residual about the mean, put through the same estimator. (A
    global mean of the render's variance would weigh pixels with few informative
    neighbours - the silhouette, where the render's noise is largest - more than the
    pairs do, and push the estimate below zero.)"""
    import time

    import equinox as eqx
    import numpy as np

    from ._lm import residuals_and_jacobian
    from ._uncertainty import _other_keys

    Rs = [np.asarray(r0, np.float64)]
    t0 = time.perf_counter()
    for k in range(keys):
        a = eqx.tree_at(lambda x: x.keys, args, _other_keys(args.keys, k))
        r, _ = residuals_and_jacobian(value, a)
        Rs.append(np.asarray(r, np.float64))
    eval_s = (time.perf_counter() - t0) / keys
    render_var, target_var = noise_from_keys(np.stack(Rs), [t.shape[:2] for t in args.targets], masks, used)
    return render_var, target_var, int(used.sum()), eval_s


def noise_from_keys(R, shapes, masks, used) -> tuple[float, float]:
    """(render variance per informative residual, target variance per residual) from
    residuals `R` (K, N) at K >= 2 keys (`measure_noise`), fireflies clipped (`CLIP`):
    the typical noise, which the samples per pixel are chosen for."""
    import numpy as np

    from ._uncertainty import _white_variance

    K1 = R.shape[0]
    n = int(used.sum())
    # fireflies (a few samples of the sphere light's highlight carrying most of a pixel's
    # value) make the render's noise heavy-tailed: one in one key outweighs the rest of
    # the image in a mean of squares. Each residual is clipped about its median over the
    # keys at CLIP robust standard deviations of the render's noise (1.4826 x the median
    # absolute deviation from the per-residual mean, corrected for the mean's share)
    med = np.median(R, axis=0)
    dev = np.abs(R - R.mean(axis=0))[:, used]
    if dev.size:
        s = 1.4826 * float(np.median(dev)) * np.sqrt(K1 / (K1 - 1))
        if s > 0:
            R = med + np.clip(R - med, -CLIP * s, CLIP * s)
    render_var = float((np.var(R, axis=0, ddof=1) * used).sum() / max(n, 1))
    rbar = R.mean(axis=0)
    white, _ = _white_variance(rbar, shapes, masks, used)
    pair_render = sum(_white_variance(R[k] - rbar, shapes, masks, used)[0] for k in range(K1)) / (K1 - 1)
    return render_var, max(white - pair_render / K1, 0.0)
