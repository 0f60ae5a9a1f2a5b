"""What a fit returns: fitted coefficients with standard errors, the loss history, the
solver's verdict and the final renders."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class MaterialFit:
    """The fitted coefficients of one translucent material.

    `sigma_a`, `sigma_s` (unreduced) and their standard errors `sigma_a_err`,
    `sigma_s_err` are RGB arrays in 1/mm. `g`, `ior`, `mm_per_unit` and
    `single_scattering` are the scene's (not fitted)."""

    name: str
    sigma_a: np.ndarray
    sigma_s: np.ndarray
    sigma_a_err: np.ndarray
    sigma_s_err: np.ndarray
    g: np.ndarray
    ior: float
    mm_per_unit: float
    single_scattering: bool
    dtype: str = "float64"  # of the scene: numbers are written with the digits that round-trip in it
    model: str = "dipole"  # the model the material was rendered with in the fit

    @property
    def sigma_s_prime(self) -> np.ndarray:
        """Reduced scattering coefficient sigma_s (1 - g) [1/mm]."""
        return self.sigma_s * (1 - self.g)

    @property
    def sigma_s_prime_err(self) -> np.ndarray:
        return self.sigma_s_err * (1 - self.g)

    def as_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "dtype"}
        out["sigma_s_prime"] = self.sigma_s_prime
        out["sigma_s_prime_err"] = self.sigma_s_prime_err
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}


@dataclasses.dataclass(frozen=True)
class StageInfo:
    """One solve of the schedule as run: resolution, sample counts, steps, verdict, time,
    and which round of re-freezing the sampling it was (see `fit_materials`' `resample`)."""

    downsample: int
    width: int
    height: int
    spp: int
    sss_samples: int
    num_steps: int
    result: str
    success: bool
    loss: float
    time_s: float
    round: int = 0  # 0: the stage's first solve; k: its k-th re-solve with sampling re-frozen
    stop: str = ""  # why the solve stopped, in words
    model: str = ""  # the model(s) of the fitted materials in this solve ("dipole", "random_walk", ...)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of `fit.fit_materials`.

    - `materials`: name -> `MaterialFit` (fitted sigma_a, sigma_s with standard errors).
    - `exposure`, `exposure_err`: fitted exposure scale per target (None unless fitted).
    - `loss_history`: the loss (0.5 * sum of squared relative residuals; the robust loss
      for BFGS) at the start and after every solver step, all stages in order;
      `history_stage`: the entry of `stages` (the solve) each loss belongs to.
    - `trial_losses`: the loss at every point a step evaluated (including rejected
      trial points of Levenberg-Marquardt's trust region).
    - `success`, `result` (the optimistix RESULTS message of the last stage, "" on
      success), `num_steps` (total solver steps), `stages` (`StageInfo` per stage).
    - `covariance`: covariance of the log-parameters (P, P), `param_names` their names;
      from the Gauss-Newton Hessian at the solution, (J^T J)^-1 s^2 with
      s^2 = sum r^2 / (n - P) over the n informative residuals (inside the mask, and
      depending on the unknowns or not zero).
    - `images`: the final model image of every target (H, W, 3), linear; `targets`,
      `masks`: what was fitted (at the last stage's resolution).
    - `rel_rmse`: relative RMSE of the fit per target over its mask,
      sqrt(mean((fit - target)^2)) / mean(target).
    - `time_s`: wall time of the whole fit (compilation included); `step_time_s`: the
      median time of one solver step of the last stage, over its re-freezing rounds (nan
      when it took one step).
    - `scene`: the (first) scene with the fitted coefficients in it.
    """

    materials: dict[str, MaterialFit]
    exposure: np.ndarray | None
    exposure_err: np.ndarray | None
    loss_history: np.ndarray
    history_stage: np.ndarray
    trial_losses: np.ndarray
    success: bool
    result: str
    num_steps: int
    stages: tuple[StageInfo, ...]
    covariance: np.ndarray
    param_names: tuple[str, ...]
    images: tuple[np.ndarray, ...]
    targets: tuple[np.ndarray, ...]
    masks: tuple[np.ndarray, ...]
    rel_rmse: np.ndarray
    time_s: float
    step_time_s: float
    solver: str
    loss: str
    scene: Any = dataclasses.field(repr=False, default=None)
    budget: Any = None  # fit._uncertainty.ErrorBudget of the standard errors (None: not computed)
    steps: tuple = ()  # fit.StepInfo of every least-squares step, all solves in order
    undetermined: float = 0.3  # threshold of `undetermined_directions` (relative standard error)
    params: Any = dataclasses.field(repr=False, default=None)  # the solution as the solver's pytree
    model: str = ""  # the model(s) of the fitted materials in the (last) fit
    ladder: tuple = ()  # a model ladder's result of every rung (`FitResult`s, first model first)
    # the nuisances of a photograph (`fit._nuisance`): white-balance gains R, G, B and
    # their errors (a held gain: 1 +- 0), a scale per light (labels in `lights`; held: 1 +- 0),
    # and the summary's lines for them (values and the parameterisation in words)
    white_balance: np.ndarray | None = None
    white_balance_err: np.ndarray | None = None
    light_scale: np.ndarray | None = None
    light_scale_err: np.ndarray | None = None
    lights: tuple[str, ...] = ()
    nuisance_lines: tuple[str, ...] = ()
    sampling: Any = None  # fit._sampling.SamplingReport: how spp was set per solve, against the time budget

    def undetermined_directions(self) -> list[tuple[float, str]]:
        """(relative standard error, description) of every eigen-direction of the
        covariance the image leaves undetermined (error above `undetermined`)."""
        from ._determination import undetermined_directions

        return undetermined_directions(self.covariance, self.param_names, self.undetermined)

    def determination(self) -> str:
        """The correlation matrix and, per material and channel, what the image fixes
        (sigma_a and sigma_s' together and separately), in words."""
        from ._determination import correlation_table, determination_lines

        return "\n".join(correlation_table(self.covariance, self.param_names)
                         + determination_lines(self.covariance, self.param_names, self.undetermined))

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix of the log-parameters."""
        d = np.sqrt(np.maximum(np.diag(self.covariance), 0))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(d, d)

    def summary(self) -> str:
        """A plain-text table of the fitted coefficients with standard errors."""
        lines = []
        for m in self.materials.values():
            lines.append(f"[materials.{m.name}]  (1/mm, value +- standard error; g = {_fmt3(m.g, '.3g')}, ior = {m.ior:.4g})")
            for key in ("sigma_a", "sigma_s", "sigma_s_prime"):
                val, err = getattr(m, key), getattr(m, key + "_err")
                cells = "  ".join(f"{v:.5g} +- {e:.2g}" for v, e in zip(val, err))
                lines.append(f"  {key:<14} R G B: {cells}")
        if self.exposure is not None:
            cells = "  ".join(f"{v:.5g} +- {e:.2g}" for v, e in zip(self.exposure, self.exposure_err))
            lines.append(f"exposure per target: {cells}")
        lines += list(self.nuisance_lines)
        und = self.undetermined_directions()
        if self.success:
            verdict = "converged" if not und else f"converged, but {len(und)} direction(s) undetermined (see below)"
        else:
            verdict = f"NOT converged: {self.result}"
        rounds = sum(1 for st in self.stages if st.round)
        solves = f" in {len(self.stages)} solves (sampling re-frozen {rounds}x)" if rounds else ""
        lines.append(f"solver {self.solver} ({self.loss} loss): {verdict} after {self.num_steps} steps{solves}; "
                     f"loss {self.loss_history[0]:.4g} -> {self.loss_history[-1]:.4g}; "
                     f"relative RMSE {', '.join(f'{r:.4f}' for r in self.rel_rmse)}")
        if self.stages and self.stages[-1].stop:
            lines.append(f"stopped: {self.stages[-1].stop}")
        per_step = (f"{self.step_time_s:.3f} s per step" if np.isfinite(self.step_time_s)
                    else "no step-to-step time (one step in the last stage)")
        lines.append(f"time {self.time_s:.1f} s (compilation included), {per_step}")
        if len(self.stages) > 1 or self.ladder:
            lines += self.stage_lines()
        if len(self.ladder) > 1:
            lines += self.ladder_lines()
        if self.sampling is not None and (self.sampling.mode == "auto" or self.sampling.budget is not None):
            lines += self.sampling.lines()
        if self.budget is not None:
            lines += self.budget.lines()
        lines.append(self.determination())
        return "\n".join(lines)

    def stage_lines(self) -> list[str]:
        """One line per solve: model, resolution, samples, steps, loss, time, why it stopped."""
        lines = ["solves:"]
        for i, st in enumerate(self.stages):
            rnd = f", re-frozen round {st.round}" if st.round else ""
            lines.append(f"  {i}: {st.model or '?'} {st.width}x{st.height} {st.spp} spp x {st.sss_samples} sss{rnd}: "
                         f"{st.num_steps} steps, loss {st.loss:.5g}, {st.time_s:.1f} s; {st.stop or st.result}")
        return lines

    def ladder_lines(self) -> list[str]:
        """Per rung of a model ladder: its coefficients with standard errors, loss, steps and time."""
        lines = ["model ladder (each rung from the solution of the one before; the coefficients above are the last's):"]
        for k, r in enumerate(self.ladder):
            verdict = "converged" if r.success else "NOT converged"
            lines.append(f"  rung {k}: {r.model}: {verdict}, {r.num_steps} steps in {len(r.stages)} solves, "
                         f"loss {r.loss_history[0]:.5g} -> {r.loss_history[-1]:.5g}, relative RMSE "
                         f"{', '.join(f'{x:.4f}' for x in r.rel_rmse)}, {r.time_s:.1f} s")
            for m in r.materials.values():
                for key in ("sigma_a", "sigma_s_prime"):
                    val, err = getattr(m, key), getattr(m, key + "_err")
                    cells = "  ".join(f"{v:.5g} +- {e:.2g}" for v, e in zip(val, err))
                    lines.append(f"    {m.name} {key:<13} R G B: {cells}")
        return lines

    def rung_dict(self) -> dict[str, Any]:
        """The numbers of one rung of a ladder (no history)."""
        return {"model": self.model, "materials": {k: m.as_dict() for k, m in self.materials.items()},
                "success": self.success, "result": self.result, "num_steps": self.num_steps,
                "loss_start": float(self.loss_history[0]), "loss": float(self.loss_history[-1]),
                "rel_rmse": self.rel_rmse.tolist(), "time_s": self.time_s, "step_time_s": self.step_time_s,
                "stages": [dataclasses.asdict(s) for s in self.stages],
                "exposure": None if self.exposure is None else self.exposure.tolist(),
                "exposure_err": None if self.exposure_err is None else self.exposure_err.tolist()}

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready numbers (no images)."""
        return {
            "model": self.model,
            "ladder": [r.rung_dict() for r in self.ladder],
            "materials": {k: m.as_dict() for k, m in self.materials.items()},
            "exposure": None if self.exposure is None else self.exposure.tolist(),
            "exposure_err": None if self.exposure_err is None else self.exposure_err.tolist(),
            **{k: (None if getattr(self, k) is None else getattr(self, k).tolist())
               for k in ("white_balance", "white_balance_err", "light_scale", "light_scale_err")},
            "lights": list(self.lights),
            "success": self.success,
            "result": self.result,
            "num_steps": self.num_steps,
            "solver": self.solver,
            "loss": self.loss,
            "loss_history": self.loss_history.tolist(),
            "history_stage": self.history_stage.tolist(),
            "trial_losses": self.trial_losses.tolist(),
            "stages": [dataclasses.asdict(s) for s in self.stages],
            "param_names": list(self.param_names),
            "covariance": self.covariance.tolist(),
            "rel_rmse": self.rel_rmse.tolist(),
            "time_s": self.time_s,
            "step_time_s": self.step_time_s,
            "error_budget": None if self.budget is None else self.budget.as_dict(),
            "sampling": None if self.sampling is None else self.sampling.as_dict(),
            "undetermined": [{"error": e, "direction": d} for e, d in self.undetermined_directions()],
        }


def _fmt3(v, spec) -> str:
    v = np.asarray(v)
    return f"{float(v[0]):{spec}}" if np.all(v == v[0]) else "[" + ", ".join(f"{float(x):{spec}}" for x in v) + "]"
