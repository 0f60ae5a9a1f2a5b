"""Nuisance parameters of a photograph: exposure, per-light radiance scale, white balance.

A photograph of a scene is, up to the camera's response (undone by decoding sRGB),

    photo_t[c] = e_t * g[c] * sum_k s_k * I_k[c]

with I_k the image the scene's light k alone would give, s_k a scale of that light's
radiance (a lamp brighter or dimmer than the scene file says), g[c] a white-balance gain
per RGB channel (one for every target: one camera) and e_t an exposure per target. The
fit's model image is exactly that (the render is linear in every light's emission, and
no light's sampling depends on its power): light scales multiply the lights' emission in
the scene before rendering, gains and exposure multiply the rendered image. Unknowns are
logs ("log_exposure" (T,), "log_light_scale" (fitted lights,), "log_wb_gain" (fitted
channels,)), so they stay positive.

**Degeneracies.** The three multiply each other: (e, g, s) -> (e a b, g / a, s / b) gives
the same image for any a, b > 0. So exactly one of them may carry the overall level:

- exposure free: it carries the level; the green gain is held at 1 (only the R and B
  gains, the colour cast relative to green, are fitted) and the first light (in the
  scene file's order) keeps its scale 1 (the others are fitted relative to it);
- else white balance free: all three gains are fitted and the first light keeps 1;
- else light scales free: every light's scale is fitted (together they are the level).

A scene with one light whose scale is asked for together with the exposure or the white
balance has nothing left to fit for it (its scale is the exposure): refused, with one
message. What no exact degeneracy removes: a gain per channel and the albedo of that
channel both brighten it; they are told apart only by the image's shape (blur, the
terminator, the specular highlight, which carries g s but no medium): the fit's
correlation matrix and "what the image determines" say how well.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._errors import FitError

LIGHT_KINDS = ("point", "directional", "sphere", "environment")
"""The order of lights in a scene's arrays (and so in `Nuisances.lights`)."""
CHANNELS = "RGB"


def light_labels(scene) -> tuple[str, ...]:
    """A label per light of `scene` in array order (point, directional, sphere lights,
    then the environment): ``"I:kind"`` with I its index in the scene file's [[lights]]
    list when the file can be read, else ``"kind J"`` (J counting lights of that kind)."""
    counts = (scene.point_lights.position.shape[0], scene.directional_lights.direction.shape[0],
              scene.sphere_lights.center.shape[0], 1 if scene.has_environment else 0)
    file_index: dict[tuple[str, int], int] = {}
    src = getattr(scene, "source", "")
    if src and os.path.isfile(src):
        try:
            with open(src, "rb") as f:
                rows = tomllib.load(f).get("lights", [])
            seen = dict.fromkeys(LIGHT_KINDS, 0)
            for i, row in enumerate(rows):
                kind = row.get("type") if isinstance(row, dict) else None
                if kind in seen:
                    file_index[(kind, seen[kind])] = i
                    seen[kind] += 1
        except (OSError, tomllib.TOMLDecodeError):
            file_index = {}
    labels = []
    for kind, n in zip(LIGHT_KINDS, counts):
        for j in range(n):
            labels.append(f"{file_index[(kind, j)]}:{kind}" if (kind, j) in file_index else f"{kind} {j}")
    return tuple(labels)


def _file_order(labels: tuple[str, ...]) -> list[int]:
    """Array indices of the lights sorted by their scene-file index (array order when
    the labels carry none)."""
    def key(i):
        head = labels[i].split(":")[0]
        return (0, int(head)) if head.isdigit() else (1, i)

    return sorted(range(len(labels)), key=key)


@dataclasses.dataclass(frozen=True)
class Nuisances:
    """Which nuisance parameters a fit has (static: hashable, part of `FitArgs`).

    - `exposure`: one exposure per target (`n_targets`).
    - `gains`: the channels (0 R, 1 G, 2 B) whose white-balance gain is fitted; the
      others are held at 1. Empty: no white balance.
    - `lights`: a label per light of the scene (array order); `light_scales`: the
      array indices of the lights whose scale is fitted (the others keep 1). Empty: no
      light scale.
    - `notes`: the parameterisation in words (printed by the fit's summary)."""

    exposure: bool
    n_targets: int
    gains: tuple[int, ...] = ()
    lights: tuple[str, ...] = ()
    light_scales: tuple[int, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def white_balance(self) -> bool:
        return bool(self.gains)

    @property
    def light_scale(self) -> bool:
        return bool(self.light_scales)

    @property
    def active(self) -> bool:
        return self.exposure or self.white_balance or self.light_scale

    # -- parameters ---------------------------------------------------------------------
    def initial(self, dtype) -> dict:
        """The nuisances' entries of the starting `params` (all at 1: log 0)."""
        out = {}
        if self.exposure:
            out["log_exposure"] = jnp.zeros((self.n_targets,), dtype)
        if self.gains:
            out["log_wb_gain"] = jnp.zeros((len(self.gains),), dtype)
        if self.light_scales:
            out["log_light_scale"] = jnp.zeros((len(self.light_scales),), dtype)
        return out

    def param_names(self, materials) -> list[str]:
        """Names of the flattened `params` vector in `ravel_pytree` order (dict keys
        sorted: log_exposure, log_light_scale, log_sigma_a, log_sigma_s, log_wb_gain)."""
        names = [f"log_exposure[{t}]" for t in range(self.n_targets)] if self.exposure else []
        names += [f"log_light_scale[{self.lights[i]}]" for i in self.light_scales]
        for key in ("sigma_a", "sigma_s"):
            names += [f"log_{key}[{m}][{c}]" for m in materials for c in CHANNELS]
        names += [f"log_wb_gain[{CHANNELS[c]}]" for c in self.gains]
        return names

    def gain_vector(self, params, dtype):
        """The (3,) white-balance gains (1 where not fitted)."""
        if not self.gains:
            return jnp.ones((3,), dtype)
        logs = jnp.zeros((3,), dtype).at[jnp.asarray(self.gains)].set(params["log_wb_gain"].astype(dtype))
        return jnp.exp(logs)

    def scale_vector(self, params, dtype):
        """The (L,) light scales in array order (1 where not fitted)."""
        L = len(self.lights)
        if not self.light_scales:
            return jnp.ones((L,), dtype)
        logs = jnp.zeros((L,), dtype).at[jnp.asarray(self.light_scales)].set(params["log_light_scale"].astype(dtype))
        return jnp.exp(logs)

    def apply_to_scene(self, scene, params):
        """`scene` with every light's emission times its scale (traceable)."""
        if not self.light_scales:
            return scene
        dt = scene.dtype
        s = self.scale_vector(params, dt)
        n_p = scene.point_lights.position.shape[0]
        n_d = scene.directional_lights.direction.shape[0]
        n_s = scene.sphere_lights.center.shape[0]
        a, b, c = n_p, n_p + n_d, n_p + n_d + n_s
        scene = eqx.tree_at(lambda x: x.point_lights.intensity, scene, scene.point_lights.intensity * s[:a, None])
        scene = eqx.tree_at(lambda x: x.directional_lights.irradiance, scene,
                            scene.directional_lights.irradiance * s[a:b, None])
        scene = eqx.tree_at(lambda x: x.sphere_lights.radiance, scene, scene.sphere_lights.radiance * s[b:c, None])
        if scene.has_environment:
            scene = eqx.tree_at(lambda x: x.environment.radiance, scene, scene.environment.radiance * s[c])
        return scene

    def apply_to_image(self, img, params, t: int):
        """The rendered image of target `t` times its exposure and the gains."""
        dt = img.dtype
        if self.gains:
            img = img * self.gain_vector(params, dt)
        if self.exposure:
            img = img * jnp.exp(params["log_exposure"][t].astype(dt))
        return img

    # -- results ------------------------------------------------------------------------
    def values(self, params, se: np.ndarray, materials) -> dict:
        """{"exposure": (value, err) (T,), "white_balance": (3,), (3,), "light_scale":
        (L,), (L,)} for the fitted ones; held entries have value 1 and error 0."""
        idx = {n: i for i, n in enumerate(self.param_names(materials))}
        out = {}
        if self.exposure:
            v = np.exp(np.asarray(params["log_exposure"], np.float64))
            out["exposure"] = (v, v * np.array([se[idx[f"log_exposure[{t}]"]] for t in range(self.n_targets)]))
        if self.gains:
            v, e = np.ones(3), np.zeros(3)
            for j, c in enumerate(self.gains):
                v[c] = np.exp(float(params["log_wb_gain"][j]))
                e[c] = v[c] * se[idx[f"log_wb_gain[{CHANNELS[c]}]"]]
            out["white_balance"] = (v, e)
        if self.light_scales:
            L = len(self.lights)
            v, e = np.ones(L), np.zeros(L)
            for j, k in enumerate(self.light_scales):
                v[k] = np.exp(float(params["log_light_scale"][j]))
                e[k] = v[k] * se[idx[f"log_light_scale[{self.lights[k]}]"]]
            out["light_scale"] = (v, e)
        return out

    def lines(self, values: dict) -> list[str]:
        """The fitted nuisances and the parameterisation, for the summary."""
        out = []
        if "white_balance" in values:
            v, e = values["white_balance"]
            cells = "  ".join(f"{v[c]:.5g} +- {e[c]:.2g}" if c in self.gains else f"{v[c]:.5g} (held)" for c in range(3))
            out.append(f"white-balance gain R G B: {cells}")
        if "light_scale" in values:
            v, e = values["light_scale"]
            cells = "  ".join(f"{self.lights[k]} {v[k]:.5g} +- {e[k]:.2g}" if k in self.light_scales
                              else f"{self.lights[k]} {v[k]:.5g} (held)" for k in _file_order(self.lights))
            out.append(f"light scale: {cells}")
        out += [f"parameterisation: {n}" for n in self.notes]
        return out


def make_nuisances(scenes, n_targets: int, *, exposure: bool = False, white_balance: bool = False,
                   light_scale: bool = False) -> Nuisances:
    """The nuisance parameters asked for, parameterised without exact degeneracy (see the
    module docstring). Raises `FitError` for a combination that cannot be determined."""
    for name, v in (("fit_exposure", exposure), ("fit_white_balance", white_balance), ("fit_light_scale", light_scale)):
        if not isinstance(v, (bool, np.bool_)):
            raise FitError(f"{name} must be True or False, got {v!r}")
    lights: tuple[str, ...] = ()
    scales: tuple[int, ...] = ()
    notes = []
    if light_scale:
        lights = light_labels(scenes[0])
        for s in scenes[1:]:
            other = light_labels(s)
            if len(other) != len(lights):
                raise FitError(f"fit_light_scale: the light scales are shared by every target's scene, but "
                               f"{scenes[0].source} has {len(lights)} light(s) and {s.source} {len(other)}")
        if not lights:
            raise FitError(f"fit_light_scale: {scenes[0].source} has no light to scale")
        order = _file_order(lights)
        if exposure or white_balance:
            carrier = "the exposure" if exposure else "the white-balance gains"
            carries = "the exposure carries" if exposure else "the white-balance gains carry"
            if len(lights) == 1:
                raise FitError(f"fit_light_scale with {'fit_exposure' if exposure else 'fit_white_balance'}: "
                               f"{scenes[0].source} has one light ({lights[0]}), whose scale is exactly "
                               f"{carrier}; fit one of them, or give a scene with two or more lights")
            scales = tuple(sorted(order[1:]))
            notes.append(f"light {lights[order[0]]} keeps scale 1 ({carries} the overall level); the "
                         f"other lights' scales are relative to it")
        else:
            scales = tuple(range(len(lights)))
            notes.append("every light's scale is fitted (no exposure or white balance: the scales carry the "
                         "overall level)")
    gains: tuple[int, ...] = ()
    if white_balance:
        if exposure:
            gains = (0, 2)
            notes.append("white balance: the green gain is held at 1 (the exposure carries the overall level); "
                         "R and B gains are relative to green")
        else:
            gains = (0, 1, 2)
            notes.append("white balance: all three gains are fitted (no exposure: they carry the overall level)")
    if exposure and (white_balance or light_scale):
        notes.append("exposure: one per target")
    return Nuisances(bool(exposure), int(n_targets), gains, lights, scales, tuple(notes))
