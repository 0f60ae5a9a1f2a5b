"""The model of a fit and the model ladder.

A fit renders its translucent materials with the model of the scene (`model =` in the
scene file, or `render.load_scene(..., sss_model=...)`): the dipole, PBD or the random
walk. `fit_materials(..., models=...)` chooses it in the fit instead:

- ``models="random_walk"`` (or one name in a sequence): every translucent material of
  every scene is rendered with that model;
- ``models=("dipole", "random_walk")``: a **ladder**: the first model is fitted from the
  start, each later one from the solution of the one before (a fast model first, then a
  polish with the exact one). Every rung is a whole fit (stages, re-freezing rounds,
  standard errors); `FitResult.ladder` keeps the result of every rung, the fit's
  coefficients and errors are the last rung's.

- ``models="auto"``: the cheapest adequate model per material, as ``model = "auto"``
  chooses it (render._auto: the measured error of each model for that medium and object
  within ``sss_tolerance``). The scene must carry those choices (loaded with
  ``sss_model="auto"``, or materials with ``model = "auto"``). The fit runs with them;
  then the rule is applied again at the fitted coefficients, and where it now demands
  another model (the fitted medium is thinner or darker than the start, say), the fit is
  polished with that model from the solution: a ladder of one or two rungs.

A rung may name its own camera samples per pixel, ``"random_walk:256"``: the random
walk draws one walk per camera sample and has no BSSRDF probe points, so it needs far
more samples than the dipole for the same noise.

The random walk is a `lax.while_loop`: only forward-mode derivatives exist. The
least-squares solvers use forward mode only (`jax.jacfwd`, `fit._lm`); BFGS, which
needs the gradient of a scalar loss in reverse mode, is refused with it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from render import Scene
from render._scene import TRANSLUCENT_MODELS

from ._errors import FitError

AUTO = "auto"
"""The rung that takes each material's model from `render._auto`'s rule (`run_auto`)."""

FORWARD_ONLY_MODELS = ("random_walk",)
"""Models whose render has forward-mode derivatives only (a `lax.while_loop`)."""


@dataclasses.dataclass(frozen=True)
class Rung:
    """One model of a ladder: its name and, optionally, the camera samples per pixel it
    renders with (None: the scene's, or the schedule's)."""

    model: str
    spp: int | None = None

    @classmethod
    def parse(cls, item) -> "Rung":
        """A `Rung`, a model name, or ``"MODEL:SPP"`` (e.g. ``"random_walk:256"``)."""
        if isinstance(item, Rung):
            rung = item
        elif isinstance(item, str):
            name, sep, spp = item.strip().partition(":")
            if sep and not spp.strip().isdigit():
                raise FitError(f"bad model {item!r}: expected MODEL or MODEL:SPP with a positive integer SPP, "
                               f"e.g. random_walk:256")
            rung = cls(name.strip(), int(spp) if sep else None)
        else:
            raise FitError(f"a model must be a name ({', '.join(TRANSLUCENT_MODELS)}), optionally MODEL:SPP, "
                           f"got {item!r}")
        if rung.model not in TRANSLUCENT_MODELS + (AUTO,):
            import difflib

            near = difflib.get_close_matches(rung.model, TRANSLUCENT_MODELS + (AUTO,), n=1, cutoff=0.5)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise FitError(f"unknown model {rung.model!r}{hint}; expected one of {', '.join(TRANSLUCENT_MODELS)} "
                           f"or {AUTO!r}")
        if rung.spp is not None and rung.spp < 1:
            raise FitError(f"bad model {item!r}: the samples per pixel must be >= 1")
        return rung

    def label(self) -> str:
        return self.model if self.spp is None else f"{self.model}:{self.spp}"


def parse_models(models) -> tuple[Rung, ...] | None:
    """`models` of `fit_materials` as rungs (None stays None: the scene's own models)."""
    if models is None:
        return None
    items = [models] if isinstance(models, (str, Rung)) else list(models) if isinstance(models, Sequence) else None
    if items is None:
        raise FitError(f"models must be a model name or a sequence of them, got {models!r}")
    if not items:
        raise FitError("models: give at least one model")
    rungs = tuple(Rung.parse(m) for m in items)
    if len(rungs) > 1 and any(r.model == AUTO for r in rungs):
        raise FitError("models: 'auto' is a ladder by itself (the chosen models, then the model the rule demands "
                       "at the fitted coefficients): give it alone")
    return rungs


def scene_models(scene: Scene, materials: Sequence[str] | None = None) -> tuple[str, ...]:
    """The distinct models of the translucent materials of `scene` (of `materials` if given)."""
    out = []
    for m in scene.structure.materials:
        if m.mtype == "translucent" and (materials is None or m.name in materials) and m.model not in out:
            out.append(m.model)
    return tuple(out)


def with_models(scene: Scene, models: dict, choices: dict | None = None) -> Scene:
    """`scene` with translucent material NAME rendered by ``models[NAME]`` (the others as
    they are); ``choices`` (name -> render._auto.ModelChoice) replaces the recorded
    choices of those materials. Checked as `with_model`."""
    st = scene.structure
    mats = []
    for m in st.materials:
        if m.mtype == "translucent" and m.name in models:
            m = dataclasses.replace(m, model=models[m.name])
            if choices and m.name in choices:
                m = dataclasses.replace(m, choice=choices[m.name])
        mats.append(m)
    mats = tuple(mats)
    if "random_walk" in models.values():
        _check_random_walk(scene, [m for m in st.materials if m.name in models and models[m.name] == "random_walk"])
    return dataclasses.replace(scene, structure=dataclasses.replace(st, materials=mats))


def with_model(scene: Scene, model: str) -> Scene:
    """`scene` with every translucent material rendered by `model` (what
    ``render.load_scene(..., sss_model=model)`` gives for the scene's file); the
    coefficients, frozen sampling and settings stay. Raises `FitError` where the scene
    cannot render with the model."""
    if model not in TRANSLUCENT_MODELS:
        raise FitError(f"unknown model {model!r}; expected one of {', '.join(TRANSLUCENT_MODELS)}")
    names = [m.name for m in scene.structure.materials if m.mtype == "translucent"]
    if all(scene.structure.material(n).model == model for n in names):
        return scene
    return with_models(scene, {n: model for n in names})


def _check_random_walk(scene: Scene, materials) -> None:
    """Refuse, with `FitError`, what the random walk cannot render: the loader's own
    check of a random-walk material (render._loader), on the scene's current values."""
    from render import SceneError
    from render._loader import _check_random_walk as check

    for m in materials:
        try:
            check(m.name, scene.material_params(m.name), scene.settings, scene.source)
        except SceneError as e:
            raise FitError(str(e)) from None


def check_solver(solver: str, scenes: Sequence[Scene], materials: Sequence[str]) -> None:
    """Refuse a solver that needs reverse-mode derivatives for a forward-only model."""
    if solver != "bfgs":
        return
    for s in scenes:
        bad = [m for m in scene_models(s) if m in FORWARD_ONLY_MODELS]
        if bad:
            raise FitError(f"solver 'bfgs' needs the gradient of the loss in reverse mode, which the {bad[0]} model "
                           f"(a lax.while_loop) does not have: use solver 'lm' or 'gn' (forward-mode Jacobian)")


def run_ladder(fit_fn, scene, targets, materials, rungs: Sequence[Rung], kwargs: dict):
    """Fit with every rung's model in turn (`fit_fn` = `fit_materials` with `kwargs`),
    each from the solution of the one before; the last rung's result with the stages,
    histories, steps and time of all rungs, and `ladder` = every rung's result."""
    results = []
    start = None
    for rung in rungs:
        r = fit_fn(scene, targets, materials, models=(rung,), _start=start, **kwargs)
        results.append(r)
        start = r.params
    return combine(results)


def run_auto(fit_fn, scene, targets, materials, rung: Rung, kwargs: dict):
    """``models="auto"`` (module docstring): fit with the models the scene's rule chose,
    apply the rule again at the fitted coefficients and, where it now demands another
    model, polish with it from the solution. Returns the combined result (`combine`):
    `ladder` holds one or two rungs."""
    scenes = scene if isinstance(scene, (list, tuple)) else [scene]
    if any(s is not scenes[0] for s in scenes[1:]):
        raise FitError("models='auto' takes one scene (for several targets, pass the one scene once)")
    sc = scenes[0]
    choices = sc.structure.model_choices()
    if not choices:
        raise FitError(f"{sc.source}: models='auto' applies the rule of model = \"auto\", and no material of this "
                       f"scene was chosen by it: load the scene with sss_model='auto' (glassmilk fit --models auto "
                       f"does), or set model = \"auto\" in its materials")
    if rung.spp is not None:
        sc = sc.with_settings(spp=rung.spp)
    first = fit_fn(sc, targets, materials, models=None, **kwargs)
    again = {}
    for name, choice in choices.items():
        fitted = first.materials.get(name)
        if fitted is None:
            continue
        new = choice.rechoose(fitted.sigma_a, fitted.sigma_s, fitted.g)
        if new.model != choice.model:
            again[name] = new
    if not again:
        return combine([first])
    polished = with_models(sc, {n: c.model for n, c in again.items()}, again)
    second = fit_fn(polished, targets, materials, models=None, _start=first.params, **kwargs)
    return combine([first, second])


def combine(results):
    """One result from the rungs' results (first model first): the last rung's
    coefficients and errors, with the stages, histories, steps and time of all of them,
    and `ladder` = every rung's result."""
    import numpy as np

    last = results[-1]
    stages, hist, hist_stage, trials, steps = [], [], [], [], []
    for r in results:
        off = len(stages)
        stages += list(r.stages)
        hist.append(np.asarray(r.loss_history))
        hist_stage.append(np.asarray(r.history_stage, int) + off)
        trials.append(np.asarray(r.trial_losses))
        steps += [dataclasses.replace(st, stage=st.stage + off) for st in r.steps]
    return dataclasses.replace(
        last, stages=tuple(stages), loss_history=np.concatenate(hist), history_stage=np.concatenate(hist_stage),
        trial_losses=np.concatenate(trials), num_steps=int(sum(r.num_steps for r in results)),
        time_s=float(sum(r.time_s for r in results)), steps=tuple(steps), ladder=tuple(results),
        model=" -> ".join(r.model for r in results))
