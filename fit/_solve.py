"""`fit_materials`: least-squares fitting of sigma_a, sigma_s to target images with
Optimistix, with standard errors, a loss history and an optional coarse-to-fine schedule.

Solvers (``solver=``):

- ``"lm"``: `optimistix.LevenbergMarquardt` on `residuals` (default);
- ``"gn"``: `optimistix.GaussNewton` (undamped; every step is taken);
- ``"bfgs"``: `optimistix.BFGS` on the scalar loss sum rho(r), for the robust losses
  ``loss="huber"`` / ``"cauchy"`` (``loss_scale`` in relative-residual units).

The two least-squares solvers run Optimistix's own search and descent one step at a time
from the host (`fit._lm`), on a Jacobian materialised by one forward-mode pass
(`jax.jacfwd`) whose tangents go through the render's chunk loop with the primal: the
memory is that of a forward render plus the residuals x unknowns matrix, not the
linearisation of the whole image. The evaluation is one `eqx.filter_jit`, so a second
fit of the same scene structure and image size compiles nothing. BFGS is one call of
`optx.minimise(..., throw=False)`; its losses are recorded through the solver's
`verbose` hook (a `jax.debug.callback`, ordered), since optimistix returns no history.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.flatten_util import ravel_pytree

from render import Scene
from render._metrics import block_average

from ._errors import FitError
from ._params import apply_params, check_materials, initial_params, param_names
from ._lm import StepInfo, residuals_and_jacobian, solve as lm_solve
from ._coverage import object_coverage
from ._nuisance import make_nuisances
from ._residuals import LOSSES, FitArgs, model_images, scalar_loss
from ._uncertainty import estimate as estimate_uncertainty
from ._uncertainty import reserved_evaluations
from ._determination import UNDETERMINED
from ._ladder import check_solver, parse_models, scene_models, with_model
from ._result import FitResult, MaterialFit, StageInfo
from ._sampling import (AUTO_BUDGET, RENDER_NOISE, SamplingReport, SolveRow, check_options, choose_spp,
                        measure_noise, target_noise_detected)
from ._targets import check_mask, check_target, read_mask, read_target

SOLVERS = ("lm", "gn", "bfgs")


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of a coarse-to-fine schedule: render at 1/`downsample` of the camera's
    resolution (targets and masks are averaged over downsample x downsample blocks, which
    equals a render at that resolution for a box pixel filter), optionally with other
    `spp` / `sss_samples`, for at most `max_steps` solver steps (default: the fit's)."""

    downsample: int = 1
    spp: int | None = None
    sss_samples: int | None = None
    max_steps: int | None = None

    @classmethod
    def parse(cls, text: str) -> "Stage":
        """``"K[:SPP[:SSS[:STEPS]]]"``, e.g. ``"4:32"`` (1/4 resolution, 32 spp)."""
        parts = text.split(":")
        if not 1 <= len(parts) <= 4 or not all(p.strip().isdigit() or p.strip() == "" for p in parts):
            raise FitError(f"bad schedule stage {text!r}: expected K[:SPP[:SSS[:STEPS]]] with positive integers, e.g. 4:32")
        vals = [int(p) if p.strip() else None for p in parts] + [None] * (4 - len(parts))
        if vals[0] is None:
            raise FitError(f"bad schedule stage {text!r}: the downsampling factor K is required")
        return cls(*vals)


# --- loss history through the solvers' verbose hook ----------------------------------------


class _Recorder:
    def __init__(self, printer: Callable | None):
        self.rows: list[tuple[float, float, float]] = []
        self.printer = printer


_RECORDERS: list[_Recorder] = []


def _host_record(trial, accepted):
    if _RECORDERS:
        rec = _RECORDERS[-1]
        rec.rows.append((float(trial), float(accepted), time.perf_counter()))
        if rec.printer is not None:
            # the solver's first step compares with a zero-initialised state: show the start's loss instead
            rec.printer(len(rec.rows), float(trial), float(accepted) if len(rec.rows) > 1 else float(trial))


def _verbose(**kw):
    """The `verbose` callable given to every solver: sends the loss at the step's trial
    point and at the last accepted point to the host (same function object every time,
    so the compiled solve is re-used between fits)."""
    jax.debug.callback(_host_record, kw["loss_this_step"][1], kw["loss_last_accepted_step"][1], ordered=True)


def make_solver(name: str, rtol: float, atol: float):
    """The optimistix solver for ``"lm"``, ``"gn"`` or ``"bfgs"``."""
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, verbose=_verbose)
    if name == "gn":
        return optx.GaussNewton(rtol=rtol, atol=atol, verbose=_verbose)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol, verbose=_verbose)
    raise FitError(f"unknown solver {name!r}; expected one of {', '.join(SOLVERS)}")


@eqx.filter_jit
def _solve_minimise(solver, y0, args: FitArgs, max_steps: int, loss: str, loss_scale: float):
    """A BFGS stage: the solve, then the residuals, Jacobian (N, P) and model images at
    the solution."""
    sol = optx.minimise(scalar_loss, solver, y0, (args, loss, loss_scale), max_steps=max_steps, throw=False)
    res, jac = residuals_and_jacobian(sol.value, args)
    return sol.value, sol.result, sol.stats["num_steps"], res, jac


_images = eqx.filter_jit(model_images)


# --- inputs ----------------------------------------------------------------------------------


def _as_list(x) -> list:
    if isinstance(x, (list, tuple)):
        return list(x)
    return [x]


def _load_targets(scenes, targets) -> list[np.ndarray]:
    out = []
    for i, (scene, t) in enumerate(zip(scenes, targets)):
        w, h = scene.camera.width, scene.camera.height
        if isinstance(t, (str, os.PathLike)):
            out.append(read_target(t, w, h))
        else:
            out.append(check_target(t, w, h, name=f"target {i}"))
    return out


def _load_masks(scenes, mask, n) -> list[np.ndarray]:
    if mask is None:
        return [np.ones((s.camera.height, s.camera.width), bool) for s in scenes]
    masks = _as_list(mask) if isinstance(mask, (list, tuple)) else [mask] * n
    if len(masks) != n:
        raise FitError(f"got {len(masks)} masks for {n} targets; give one mask, or one per target")
    out = []
    for i, (scene, m) in enumerate(zip(scenes, masks)):
        w, h = scene.camera.width, scene.camera.height
        if m is None:
            out.append(np.ones((h, w), bool))
        elif isinstance(m, (str, os.PathLike)):
            out.append(read_mask(m, w, h))
        else:
            out.append(check_mask(m, w, h, name=f"mask {i}"))
    return out


def _block_min(mask: np.ndarray, k: int) -> np.ndarray:
    h, w = mask.shape
    return mask[: h // k * k, : w // k * k].reshape(h // k, k, w // k, k).all(axis=(1, 3))


def _stage_inputs(scenes, targets, masks, stage: Stage, names):
    """Scenes, targets and masks at the stage's resolution and sample counts."""
    k = stage.downsample
    if not isinstance(k, int) or k < 1:
        raise FitError(f"schedule: the downsampling factor must be a positive integer, got {k!r}")
    out_s, out_t, out_m = [], [], []
    done: dict[int, Scene] = {}  # the same scene for several targets stays one object (rendered once)
    for scene, tgt, m, name in zip(scenes, targets, masks, names):
        original = scene
        w, h = scene.camera.width, scene.camera.height
        if w % k or h % k:
            raise FitError(f"schedule: downsampling by {k} needs the image size to be a multiple of {k}, "
                           f"but {name} is {w}x{h}")
        changes = {key: v for key, v in (("spp", stage.spp), ("sss_samples", stage.sss_samples)) if v is not None}
        if changes:
            try:
                scene = scene.with_settings(**changes)
            except ValueError as e:
                raise FitError(f"schedule: {e}") from None
        if k > 1:
            scene = scene.with_camera(width=w // k, height=h // k)
        scene = done.setdefault(id(original), scene)
        if k > 1:
            tgt = block_average(tgt, k)
            m = _block_min(m, k)
            if not m.any():
                raise FitError(f"schedule: at 1/{k} resolution no {k}x{k} block of {name} lies wholly inside the mask")
        out_s.append(scene)
        out_t.append(tgt)
        out_m.append(m)
    return out_s, out_t, out_m


def _freeze_sampling(scenes, params, names):
    """Each distinct scene with its BSSRDF sampling frozen at `params` (the fit's unknowns
    put into the scene); the same scene object for several targets stays one object."""
    done: dict[int, Scene] = {}
    return [done.setdefault(id(s), apply_params(s, params, names).with_frozen_sampling()) for s in scenes]


def _make_args(scenes, keys, targets, masks, materials, fit_exposure, nuisances=None) -> FitArgs:
    uniq, ukeys, scene_of = [], [], []
    for s, k in zip(scenes, keys):
        for j, (u, uk) in enumerate(zip(uniq, ukeys)):
            if u is s and uk is k:
                scene_of.append(j)
                break
        else:
            uniq.append(s)
            ukeys.append(k)
            scene_of.append(len(uniq) - 1)
    tgts, wts = [], []
    for s, t, m in zip(scenes, targets, masks):
        dt = s.dtype
        mean = float(np.mean(t[m]))
        tgts.append(jnp.asarray(t, dt))
        wts.append(jnp.asarray(m[..., None] / mean, dt))
    return FitArgs(tuple(uniq), tuple(ukeys), tuple(tgts), tuple(wts), tuple(scene_of), tuple(materials), fit_exposure,
                   nuisances)


# --- the sampling the fitter chooses (fit._sampling) ----------------------------------------


def _kept_back(jacobian_keys: int) -> int:
    """Evaluations the time budget keeps back after the last solve: the fitted images'
    render and the standard errors' (`fit._uncertainty.reserved_evaluations`)."""
    return 1 + reserved_evaluations(jacobian_keys)


def _choose_sampling(stages, chosen_stage, report, y, args, res, jac, used_s, s_masks, stage0, spp0, evals0,
                     target_noise, render_noise, budget, elapsed, compile_s, resample, jacobian_keys) -> float | None:
    """After the first solve: measure the render's and the target's noise at its solution
    (`MEASURE_KEYS` more keys), choose spp for every later stage the schedule leaves free
    (`fit._sampling.choose_spp`), write the choices into `stages` and `report`, and
    return the cost of one evaluation x k^2 / spp measured by the extra keys (None:
    nothing measured, because no later stage is free or the budget is spent)."""
    later = [i for i in range(1, len(stages)) if stages[i].spp is None and stages[i].sss_samples is None]
    if not later:
        report.notes.append("every later stage sets its own spp / sss_samples: nothing chosen")
        return None
    if budget is not None and elapsed >= budget:
        report.notes.append(f"budget: {elapsed:.0f} s of {budget:.0f} s spent by the first solve: no noise measured, "
                            f"the later stages keep the scene's samples")
        return None
    t_measure = time.perf_counter()
    informative = used_s & (np.any(np.asarray(jac) != 0, axis=1) | (np.asarray(res) != 0))
    render_var, target_var, n_used, eval_s = measure_noise(y, args, res, informative, s_masks)
    k0 = stage0.downsample
    if target_noise is not None:
        vt_full, report.target_source = float(target_noise) ** 2, "given"
    else:
        vt_full = target_var * k0 ** 2
        report.target_source = (f"estimated at the first solve's solution from pixel-to-pixel differences"
                                + (f", at 1/{k0} resolution x {k0}" if k0 > 1 else ""))
    report.target_noise = float(np.sqrt(vt_full))
    if report.rows:
        report.rows[-1].ratio = float(np.sqrt(render_var / (vt_full / k0 ** 2))) if vt_full > 0 else float("inf")
        report.rows[-1].ratio_source = "measured"
    if target_noise is None and not target_noise_detected(target_var, render_var, n_used):
        report.notes.append(f"the target's noise ({100 * np.sqrt(target_var):.2g}% per residual, estimated) "
                            f"is not measurably above 0 next to the render's ({100 * np.sqrt(render_var):.2g}%): a "
                            f"noise-free target, or one whose noise is too small to tell; the scene's {spp0} spp kept "
                            f"(give target_noise / --target-noise to set the goal)")
        for i in later:
            stages[i] = dataclasses.replace(stages[i], spp=spp0)
        return eval_s * k0 ** 2 / spp0
    left = None if budget is None else budget - elapsed - (time.perf_counter() - t_measure)
    n_solve = max(3, -(-evals0 // 2))  # a later solve starts nearer the solution
    # intermediate stages first, each at most an equal share of what is left; the last gets the rest
    for i in later:
        last = i == len(stages) - 1
        k = stages[i].downsample
        goal = render_noise if last else 2 * render_noise
        n = n_solve * (1 + resample) + _kept_back(jacobian_keys) if last else n_solve
        share = None
        if left is not None:
            share = left - compile_s if last else (left - compile_s) / (len(stages) - i)
        c = choose_spp(spp0, render_var, vt_full / k ** 2, goal, eval_s * (k0 / k) ** 2, n, share)
        stages[i] = dataclasses.replace(stages[i], spp=c.spp)
        chosen_stage.add(i)
        report.predicted[i] = c.ratio
        if left is not None:
            left -= c.time_s + compile_s
        need = ("a noise-free target" if c.needed_spp == float("inf") else f"{c.needed_spp:.0f} spp")
        if c.limit == "budget":
            report.notes.append(f"stage {i}: the goal ({goal:g}) needs {need}; the budget allows {c.spp} spp "
                                f"(predicted render noise / target noise {c.ratio:.2f})")
        elif c.limit == "cap":
            report.notes.append(f"stage {i}: the goal ({goal:g}) needs {need}; capped at {c.spp} spp "
                                f"(MAX_FACTOR x the scene's; predicted ratio {c.ratio:.2f})")
        report.notes.append(f"stage {i}: {c.spp} spp chosen, predicted render noise / target noise {c.ratio:.2f}, "
                            f"about {c.time_s:.0f} s")
    return eval_s * k0 ** 2 / spp0


# --- the fit ---------------------------------------------------------------------------------


def fit_materials(
    scene: Scene | Sequence[Scene],
    targets,
    materials: str | Sequence[str],
    *,
    mask=None,
    fit_exposure: bool = False,
    solver: str = "lm",
    loss: str = "l2",
    loss_scale: float = 0.1,
    init=None,
    schedule: Sequence[Stage | str] | None = None,
    key=None,
    max_steps: int = 100,
    rtol: float = 1e-5,
    atol: float = 1e-6,
    progress: Callable[[int, float, float], None] | None = None,
    resample: int = 2,
    resample_tol: float = 1e-3,
    on_step: Callable[[StepInfo], None] | None = None,
    noise_tol: float = 0.02,
    jacobian_keys: int = 4,
    target_noise: float | None = None,
    undetermined: float = UNDETERMINED,
    models=None,
    _start: dict | None = None,
    fit_white_balance: bool = False,
    fit_light_scale: bool = False,
    mask_object: bool | float = False,
    sampling: str = "scene",
    budget: float | None = None,
    render_noise: float = RENDER_NOISE,
) -> FitResult:
    """Fit sigma_a and sigma_s (RGB, 1/mm) of translucent `materials` so that renders of
    `scene` match `targets`.

    **Arguments:**

    - `scene`: a `render.Scene`, or one scene per target (e.g. different views or
      lights of the same materials).
    - `targets`: one target or a list: image paths (EXR linear; PNG/JPEG decoded from
      sRGB) or linear (H, W, 3) arrays, each the size of its scene's camera.
    - `materials`: name(s) of the translucent materials to fit.
    - `mask`: None, one mask for every target, or one per target (path or array;
      non-zero = use the pixel).
    - `fit_exposure`: also fit one exposure scale per target (absorbs an unknown light
      level; the absolute albedo is then only constrained by colour and blur).
    - `solver`: ``"lm"`` (Levenberg-Marquardt, default), ``"gn"`` (Gauss-Newton) or
      ``"bfgs"`` (BFGS on a scalar loss); `loss`: ``"l2"``, ``"huber"`` or ``"cauchy"``
      (robust losses need ``solver="bfgs"``) with scale `loss_scale` (relative units).
    - `init`: initial guess: None (the scene's values), a preset name for every
      material, or a mapping material -> preset name or {"sigma_a": ..., "sigma_s": ...}.
    - `schedule`: stages, coarse first (`Stage` or ``"K[:SPP[:SSS[:STEPS]]]"``); default
      one stage at full resolution.
    - `key`: the fixed `jax.random` key of every render (default: each scene's seed).
    - `max_steps`, `rtol`, `atol`: solver limits (tolerances on the log-parameters and
      on the relative residuals, optimistix's Cauchy termination).
    - `progress`: called on the host after every step with (step, trial loss, loss of
      the point the step started from).
    - `on_step`: called on the host after every least-squares step with its
      `StepInfo` (trial loss, the loss it is compared with, step norm, damping, accepted
      or not; ``info.line()`` formats it). Not called by BFGS.
    - `noise_tol`: the least-squares solves stop once the Gauss-Newton step (or the
      last accepted step) changes the loss by less than `noise_tol` x the residual
      variance, i.e. moves the solution by less than sqrt(2 noise_tol) standard errors
      (0.2 by default): beyond that the solver would fit the noise of the fixed-key
      render. They also stop when the trust region collapses (see `fit._lm`).
    - `resample`, `resample_tol`: every solve renders with its BSSRDF sampling frozen at
      the parameters it starts from (`render.Scene.with_frozen_sampling`), which makes
      the fixed-key residuals smooth in the unknowns. The samples then follow the start,
      not the solution; so the last stage is solved again with the sampling re-frozen at
      the solution, up to `resample` more times, until no log-parameter moves by more
      than `resample_tol`. Each round is one more `StageInfo` (its `round` counts).

    - `jacobian_keys`: at the solution the residuals and Jacobian are evaluated with this
      many other keys; the standard errors then include the fit's own render noise and
      the Jacobian's (`fit._uncertainty`). 0: the fixed-key formula s^2 (J^T J)^-1,
      which ignores both.
    - `target_noise`: the target's per-pixel noise (standard deviation) as a fraction of
      its mean over the mask; default: estimated from the residual.
    - `undetermined`: a direction of the log-parameters whose standard error exceeds
      this (0.3 = 30%) is reported as undetermined, and the fit is not called
      converged without saying so (`FitResult.determination`).
    - `models`: None (render with the scene's models), a model name (``"dipole"``,
      ``"pbd"``, ``"random_walk"``: every translucent material of every scene), or a
      ladder ``("dipole", "random_walk")``: fit with each model in turn, each from the
      solution of the one before; an entry ``"MODEL:SPP"`` also sets that rung's camera
      samples per pixel (fit/_ladder.py). `FitResult.ladder` holds every rung's result.
      The random walk has forward-mode derivatives only: it needs ``solver="lm"`` or
      ``"gn"``. ``"auto"``: the models `model = "auto"` chose (the scene must carry
      those choices: load it with ``sss_model="auto"``), then, if the rule demands
      another model at the fitted coefficients, a polish with it (fit/_ladder.py).
    - `fit_white_balance`: also fit a white-balance gain per RGB channel (one set for
      every target); `fit_light_scale`: a radiance scale per light of the scene (shared
      by the targets). With `fit_exposure` these are parameterised without exact
      degeneracy (green gain and the first light held at 1, see `fit._nuisance`), and a
      combination that cannot be determined (one light's scale with the exposure or the
      white balance) is refused.
    - `mask_object`: True: use only pixels wholly covered by shapes of the fitted
      materials (`fit.object_coverage`); a number in (0, 1]: pixels covered at least
      that much. Combined with `mask` (both must select a pixel).

    - `sampling`: ``"scene"`` (default: the scene's spp / sss_samples, and the
      schedule's); ``"auto"``: the fitter chooses the camera samples per pixel of every
      stage after the first (whose own spp / sss the schedule does not set) so that the
      render's noise is `render_noise` (0.5) x the target's in the last stage, within
      `budget` (`fit._sampling`; the command line's default when --spp / --sss-samples
      are not given). Without a schedule, "auto" solves first at 1/2 resolution (images
      of 32 px and more) at the scene's samples, then at full resolution at the chosen.
    - `budget`: seconds of wall time for the whole fit (compilation included; default
      `fit._sampling.AUTO_BUDGET` = 600 with ``sampling="auto"``, none otherwise): caps
      the chosen samples, the steps of every solve after the first and the re-freezing
      rounds, reported in `FitResult.sampling`.

    **Returns:** a `FitResult`. Standard errors (log-parameters, propagated to 1/mm by
    the delta method: err(sigma) = sigma err(log sigma)) are those of the last stage;
    n counts the residuals inside the mask that depend on the unknowns or are not zero.

    **Raises:** `FitError` (a ValueError) for bad targets, masks, materials or options;
    `render.ImageError` for unreadable image files.
    """
    kwargs = {k: v for k, v in locals().items() if k not in ("scene", "targets", "materials", "models", "_start")}
    rungs = parse_models(models)
    if rungs is not None and rungs[0].model == "auto":
        from ._ladder import run_auto

        return run_auto(fit_materials, scene, targets, materials, rungs[0], kwargs)
    if rungs is not None and len(rungs) > 1:
        from ._ladder import run_ladder

        return run_ladder(fit_materials, scene, targets, materials, rungs, kwargs)
    t_start = time.perf_counter()
    check_options(sampling, budget, render_noise)
    if solver not in SOLVERS:
        raise FitError(f"unknown solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    if loss not in LOSSES:
        raise FitError(f"unknown loss {loss!r}; expected one of {', '.join(LOSSES)}")
    if loss != "l2" and solver != "bfgs":
        raise FitError(f"loss {loss!r} is a robust scalar loss: use solver='bfgs' (lm and gn minimise the plain sum of squares)")
    if not (isinstance(loss_scale, (int, float)) and loss_scale > 0):
        raise FitError(f"loss_scale must be a positive number, got {loss_scale!r}")
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise FitError(f"max_steps must be a positive integer, got {max_steps!r}")
    target_list = _as_list(targets)
    if not target_list:
        raise FitError("no target image given")
    scenes = _as_list(scene)
    if len(scenes) == 1:
        scenes = scenes * len(target_list)
    if len(scenes) != len(target_list):
        raise FitError(f"got {len(scenes)} scenes for {len(target_list)} targets; give one scene, or one per target")
    for s in scenes:
        if not isinstance(s, Scene):
            raise FitError(f"expected a render.Scene, got {type(s).__name__}")
    if rungs is not None:
        converted: dict[int, Scene] = {}  # the same scene for several targets stays one object
        for i, s in enumerate(scenes):
            if id(s) not in converted:
                c = with_model(s, rungs[0].model)
                if rungs[0].spp is not None:
                    c = c.with_settings(spp=rungs[0].spp)
                converted[id(s)] = c
            scenes[i] = converted[id(s)]
    check_solver(solver, scenes, materials if not isinstance(materials, str) else (materials,))
    if not (isinstance(jacobian_keys, int) and jacobian_keys >= 0):
        raise FitError(f"jacobian_keys must be a non-negative integer, got {jacobian_keys!r}")
    if target_noise is not None and not (isinstance(target_noise, (int, float)) and target_noise > 0):
        raise FitError(f"target_noise must be a positive number (per-pixel noise as a fraction of the target's "
                       f"mean), got {target_noise!r}")
    if not (isinstance(noise_tol, (int, float)) and noise_tol >= 0):
        raise FitError(f"noise_tol must be a non-negative number, got {noise_tol!r}")
    if not (isinstance(resample, int) and resample >= 0):
        raise FitError(f"resample must be a non-negative integer, got {resample!r}")
    names = check_materials(scenes[0], materials)
    for s in scenes[1:]:
        check_materials(s, names)
    nz = make_nuisances(scenes, len(target_list), exposure=fit_exposure, white_balance=fit_white_balance,
                        light_scale=fit_light_scale)
    if not (nz.white_balance or nz.light_scale):
        nz = None  # the exposure alone: as before
    if isinstance(mask_object, bool) or mask_object is None:
        cover_min = 1.0 if mask_object else None
    elif isinstance(mask_object, (int, float)) and 0 < mask_object <= 1:
        cover_min = float(mask_object)
    else:
        raise FitError(f"mask_object must be True, False or a coverage fraction in (0, 1], got {mask_object!r}")
    tgts = _load_targets(scenes, target_list)
    masks = _load_masks(scenes, mask, len(tgts))
    if cover_min is not None:
        covers: dict[int, np.ndarray] = {}
        for i, s in enumerate(scenes):
            cov = covers.setdefault(id(s), object_coverage(s, names))
            masks[i] = masks[i] & (cov >= cover_min - 1e-9)
            if not masks[i].any():
                raise FitError(f"mask_object: no pixel of target {i} is covered {cover_min:g} by "
                               f"{', '.join(names)}" + (" inside the mask" if mask is not None else ""))
    tnames = [str(t) if isinstance(t, (str, os.PathLike)) else f"target {i}" for i, t in enumerate(target_list)]
    for t, m, n in zip(tgts, masks, tnames):
        if not t[m].max() > 0:
            raise FitError(f"{n}: the target is black everywhere inside the mask")
    seed_keys: dict[int, jax.Array] = {}  # one key object per distinct scene, so repeats render once
    keys = [key if key is not None else seed_keys.setdefault(id(s), jax.random.key(s.settings.seed)) for s in scenes]
    stages = [Stage() if s is None else Stage.parse(s) if isinstance(s, str) else s for s in (schedule or [None])]
    if not stages:
        raise FitError("schedule: give at least one stage")
    auto = sampling == "auto"
    why = "spp / sss_samples not set for the fit" if auto else "sampling='scene'"
    if auto and rungs is not None and rungs[0].spp is not None:
        auto, why = False, f"the model rung {rungs[0].model}:{rungs[0].spp} sets the spp"
    if auto and len(stages) == 1 and stages[0].spp is None and stages[0].sss_samples is None:
        stages = [stages[0], Stage(stages[0].downsample, max_steps=stages[0].max_steps)]
        runs_appended = True
    else:
        runs_appended = False
    if budget is None and auto:
        budget = AUTO_BUDGET
    report = SamplingReport("auto" if auto else "scene", why, float(render_noise), budget)
    chosen_stage: set[int] = set()
    unit_cost = None  # seconds of one residual + Jacobian evaluation per camera sample per full-resolution pixel... x k^2 / spp
    compile_s = 0.0  # the first solve's time beyond its evaluations: compiling a new setting
    budget_stop = False

    y = initial_params(scenes[0], names, len(tgts), fit_exposure and nz is None, init) if _start is None else _start
    if nz is not None and _start is None:
        y = {**y, **nz.initial(jnp.result_type(float))}
    sol_obj = make_solver(solver, rtol, atol)
    losses, stage_of, trials, infos = [], [], [], []
    step_times: dict = {}  # stage -> the times of its solver steps, over its re-freezing rounds
    all_steps: list[StepInfo] = []
    last = None
    runs = [(si, 0) for si in range(len(stages))]
    i_run = 0
    while i_run < len(runs):
        si, rnd = runs[i_run]
        stage = stages[si]
        i_run += 1
        run_max_steps = stage.max_steps or max_steps
        if budget is not None and i_run > 1 and unit_cost is not None:
            spp_s = stage.spp or scenes[0].settings.spp
            per_eval = unit_cost * spp_s / stage.downsample ** 2
            new_setting = rnd == 0  # a new stage compiles its setting
            left = budget - (time.perf_counter() - t_start) - _kept_back(jacobian_keys) * per_eval \
                - (compile_s if new_setting else 0.0)
            fit_steps = int(left // per_eval) - 1  # the start's evaluation, then one per step
            what = f"stage {si}" + (f" round {rnd}" if rnd else "")
            if fit_steps < 1:
                report.notes.append(f"budget: {what} and what follows skipped ({max(left, 0):.0f} s left after "
                                    f"reserving the standard errors' evaluations, {per_eval:.1f} s per evaluation)")
                budget_stop = True
                break
            if fit_steps < run_max_steps:
                report.notes.append(f"budget: {what} capped at {fit_steps} steps (of {run_max_steps})")
                run_max_steps = fit_steps
        s_scenes, s_tgts, s_masks = _stage_inputs(scenes, tgts, masks, stage, tnames)
        s_scenes = _freeze_sampling(s_scenes, y, names)
        args = _make_args(s_scenes, keys, s_tgts, s_masks, names, fit_exposure, nz)
        used_s = np.concatenate([np.repeat(m.ravel(), 3) for m in s_masks])

        def n_informative(r, J, used_s=used_s):
            return int(np.sum(used_s & (np.any(J != 0, axis=1) | (r != 0))))

        t0 = time.perf_counter()
        y_before = y
        stamps = []
        stage_index = len(infos)
        if solver == "bfgs":
            rec = _Recorder(progress)
            _RECORDERS.append(rec)
            try:
                value, result, nsteps, res, jac = _solve_minimise(sol_obj, y, args, run_max_steps,
                                                                   loss, float(loss_scale))
                jax.block_until_ready((value, res, jac))
                jax.effects_barrier()
            finally:
                _RECORDERS.remove(rec)
            res = np.asarray(res, np.float64)
            jac = np.asarray(jac, np.float64)
            final_loss = float(np.sum(np.asarray(LOSSES[loss](res, float(loss_scale)))))
            # loss after step k = the last accepted loss seen by step k + 1; the first step sees the start
            rows = rec.rows
            hist = ([rows[0][0]] if rows else []) + [r[1] for r in rows[1:]] + [final_loss]
            stage_trials = [r[0] for r in rows]
            stamps = [r[2] for r in rows]
            ok = bool(result == optx.RESULTS.successful)
            msg = "" if ok else optx.RESULTS[result]
            stop = "" if ok else msg
            nsteps = int(nsteps)
        else:
            def on_step_host(info: StepInfo, stage_index=stage_index):
                stamps.append(time.perf_counter())
                info = dataclasses.replace(info, stage=stage_index)
                if on_step is not None:
                    on_step(info)
                if progress is not None:
                    progress(len(stamps), info.loss, info.current)

            out = lm_solve(sol_obj, y, args, max_steps=run_max_steps, rtol=rtol, atol=atol,
                           noise_tol=noise_tol, n_informative=n_informative, on_step=on_step_host)
            value, res, jac = out.value, out.residual, out.jacobian
            final_loss = 0.5 * float(res @ res)
            best = [out.start_loss]
            for st in out.steps:
                best.append(st.loss if st.accepted else best[-1])
            hist = best
            stage_trials = [st.loss for st in out.steps]
            ok, msg, stop, nsteps = out.success, out.message, out.stop, out.num_steps
            all_steps.extend(dataclasses.replace(st, stage=stage_index) for st in out.steps)
        imgs = _images(value, args)
        jax.block_until_ready(imgs)
        elapsed = time.perf_counter() - t0
        y = value
        losses += hist
        stage_of += [stage_index] * len(hist)
        trials += stage_trials
        times = step_times.setdefault(si, [])
        times.extend(np.diff(stamps).tolist())
        # a round of one step has no step-to-step time of its own: its stage's other rounds'
        step_time = float(np.median(times)) if times else float("nan")
        sc0 = s_scenes[0]
        infos.append(StageInfo(stage.downsample, sc0.camera.width, sc0.camera.height, sc0.settings.spp,
                               sc0.settings.sss_samples, int(nsteps), msg, ok, final_loss, elapsed, rnd, stop,
                               "+".join(scene_models(sc0, names))))
        last = (args, res, np.asarray(jac, np.float64), imgs, s_tgts, s_masks, step_time, ok, msg)
        per_eval = step_time if np.isfinite(step_time) else elapsed / (int(nsteps) + 1)
        if unit_cost is None:
            compile_s = max(elapsed - (int(nsteps) + 1) * per_eval, 0.0)
        unit_cost = per_eval * stage.downsample ** 2 / sc0.settings.spp
        report.rows.append(SolveRow(len(infos) - 1, stage.downsample, sc0.settings.spp, sc0.settings.sss_samples,
                                    report.predicted.get(si, float("nan")), "predicted" if si in report.predicted else "",
                                    elapsed, time.perf_counter() - t_start, si in chosen_stage))
        if auto and i_run == 1 and len(stages) > 1:
            unit_cost = _choose_sampling(stages, chosen_stage, report, y, args, res, jac, used_s, s_masks, stage,
                                         sc0.settings.spp, int(nsteps) + 1, target_noise, render_noise, budget,
                                         time.perf_counter() - t_start, compile_s, resample,
                                         jacobian_keys) or unit_cost
            if runs_appended and stages[1] == dataclasses.replace(stages[0], spp=stages[1].spp) \
                    and stages[1].spp == sc0.settings.spp:
                # the appended stage is the first one again: its re-freezing rounds instead
                del stages[1]
                runs = [r for r in runs if r[0] != 1]
        # the last stage again, with the sampling frozen at the new solution, until the
        # solution stops moving (`resample_tol`, in log units) or `resample` rounds are spent
        change = float(np.max(np.abs(np.asarray(ravel_pytree(y)[0]) - np.asarray(ravel_pytree(y_before)[0]))))
        if si == len(stages) - 1 and rnd < resample and change > resample_tol:
            runs.append((si, rnd + 1))

    args, res, jac, imgs, s_tgts, s_masks, step_time, ok, msg = last
    flat, _ = ravel_pytree(y)
    P = flat.shape[0]
    used = np.concatenate([np.repeat(m.ravel(), 3) for m in s_masks])
    # residuals that carry information: inside the masks, and depending on the unknowns or
    # not fitted exactly (a background pixel that the model reproduces whatever the
    # parameters adds no degree of freedom to the residual variance)
    informative = used & (np.any(jac != 0, axis=1) | (res != 0))
    y_fit = y
    y, cov, errors = estimate_uncertainty(y, args, res, jac, informative, s_masks, keys=jacobian_keys,
                                          target_noise=target_noise, rounds=None if loss == "l2" else 0)
    if y is not y_fit:  # moved to the root of the decorrelated estimating equation (fit._uncertainty)
        imgs = _images(y, args)
    if jacobian_keys > 0 and errors.target > 0 and report.rows:
        report.rows[-1].ratio, report.rows[-1].ratio_source = float(np.sqrt(errors.render / errors.target)), "measured"
    report.total_s = time.perf_counter() - t_start
    if budget_stop or (budget is not None and report.total_s > budget):
        report.notes.append(f"budget: {report.total_s:.0f} s spent of {budget:.0f} s")
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    pnames = nz.param_names(names) if nz is not None else param_names(names, len(tgts) if fit_exposure else 0)
    idx = {n: i for i, n in enumerate(pnames)}

    mats = {}
    for mi, name in enumerate(names):
        p = scenes[0].material_params(name)
        info = scenes[0].structure.material(name)
        sa = np.exp(np.asarray(y["log_sigma_a"][mi], np.float64))
        ss = np.exp(np.asarray(y["log_sigma_s"][mi], np.float64))
        sa_e = sa * np.array([se[idx[f"log_sigma_a[{name}][{c}]"]] for c in "RGB"])
        ss_e = ss * np.array([se[idx[f"log_sigma_s[{name}][{c}]"]] for c in "RGB"])
        mats[name] = MaterialFit(name, sa, ss, sa_e, ss_e, np.asarray(p["g"], np.float64), float(p["ior"]),
                                 float(p["mm_per_unit"]), bool(info.single_scattering),
                                 str(np.dtype(scenes[0].dtype)), info.model)
    exposure = exposure_err = None
    if fit_exposure:
        exposure = np.exp(np.asarray(y["log_exposure"], np.float64))
        exposure_err = exposure * np.array([se[idx[f"log_exposure[{t}]"]] for t in range(len(tgts))])
    photo = {}
    if nz is not None:
        vals = nz.values(y, se, names)
        photo = dict(white_balance=vals.get("white_balance", (None, None))[0],
                     white_balance_err=vals.get("white_balance", (None, None))[1],
                     light_scale=vals.get("light_scale", (None, None))[0],
                     light_scale_err=vals.get("light_scale", (None, None))[1],
                     lights=nz.lights, nuisance_lines=tuple(nz.lines(vals)))
    images = tuple(np.asarray(i, np.float32) for i in imgs)
    rel = np.array([np.sqrt(np.mean(((im - t) ** 2)[m])) / np.mean(t[m]) for im, t, m in zip(images, s_tgts, s_masks)])
    fitted_scene = apply_params(scenes[0], y, names)
    return FitResult(
        materials=mats, exposure=exposure, exposure_err=exposure_err,
        loss_history=np.asarray(losses), history_stage=np.asarray(stage_of, int), trial_losses=np.asarray(trials),
        success=ok, result=msg, num_steps=int(sum(i.num_steps for i in infos)), stages=tuple(infos),
        covariance=cov, param_names=tuple(pnames), images=images, targets=tuple(np.asarray(t, np.float32) for t in s_tgts),
        masks=tuple(s_masks), rel_rmse=rel, time_s=time.perf_counter() - t_start, step_time_s=step_time,
        solver=solver, loss=loss, scene=fitted_scene, budget=errors, steps=tuple(all_steps),
        sampling=report,
        undetermined=float(undetermined), params=y, model="+".join(scene_models(scenes[0], names)), **photo,
    )
