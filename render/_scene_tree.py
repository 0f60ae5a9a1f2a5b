"""The scene's array pytrees (equinox modules): numeric leaves traced, structure static.

The static structure (`Structure`, `RenderSettings`, `ShapeInfo`, `MaterialInfo`) is plain
Python in `render._scene`; see its docstring.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._scene import RenderSettings, Structure


class Camera(eqx.Module):
    """Pinhole camera. Differentiable: eye, look_at, up, fov (degrees, vertical)."""

    eye: Float[Array, "3"]
    look_at: Float[Array, "3"]
    up: Float[Array, "3"]
    fov: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)


class Spheres(eqx.Module):
    """N spheres. Differentiable: center, radius (both move visibility edges)."""

    center: Float[Array, "n 3"]
    radius: Float[Array, " n"]


class Planes(eqx.Module):
    """N planes bounding the half-space behind `normal` (unit). `u_axis` is the unit
    in-plane u direction of the checker frame; v = normal x u."""

    point: Float[Array, "n 3"]
    normal: Float[Array, "n 3"]
    u_axis: Float[Array, "n 3"]


class Cylinders(eqx.Module):
    """N capped cylinders from `base` along unit `axis` for `height`."""

    base: Float[Array, "n 3"]
    axis: Float[Array, "n 3"]
    radius: Float[Array, " n"]
    height: Float[Array, " n"]


class PointLights(eqx.Module):
    position: Float[Array, "n 3"]
    intensity: Float[Array, "n 3"]  # W/sr per channel


class DirectionalLights(eqx.Module):
    """Directional lights; a light with a beam lights only the points within
    `beam_radius` of the axis through `beam_origin` along `direction` (a collimated beam,
    `render._lights.beam_mask`). Both beam fields are None in a scene without beams (it
    pays nothing); otherwise a light without a beam has radius inf."""

    direction: Float[Array, "n 3"]  # unit, the way the light travels
    irradiance: Float[Array, "n 3"]  # on a surface facing it
    beam_origin: Float[Array, "n 3"] | None = None  # a point on the beam's axis
    beam_radius: Float[Array, " n"] | None = None  # scene units (inf: no beam)


class SphereLights(eqx.Module):
    center: Float[Array, "n 3"]
    radius: Float[Array, " n"]
    radiance: Float[Array, "n 3"]


class Environment(eqx.Module):
    radiance: Float[Array, "3"]  # constant radiance of every escaping direction


class Diffuse(eqx.Module):
    albedo: Float[Array, "n 3"]
    checker_albedo: Float[Array, "n 3"]
    checker_size: Float[Array, " n"]  # scene units; unused where has_checker is False


class Mirror(eqx.Module):
    reflectance: Float[Array, "n 3"]


class Dielectric(eqx.Module):
    ior: Float[Array, " n"]
    absorption: Float[Array, "n 3"]  # Beer-Lambert coefficient per scene unit


class Translucent(eqx.Module):
    """Dipole materials. sigma_a, sigma_s in 1/mm (unreduced sigma_s), g per channel,
    ior of the material, and mm_per_unit (millimetres per scene unit)."""

    sigma_a: Float[Array, "n 3"]
    sigma_s: Float[Array, "n 3"]
    g: Float[Array, "n 3"]
    ior: Float[Array, " n"]
    mm_per_unit: Float[Array, " n"]


class Scene(eqx.Module):
    """A whole scene. Build it with `render.load_scene` or `render.scene_from_dict`.

    Numeric leaves are differentiable; `structure` and `settings` are static.
    """

    camera: Camera
    spheres: Spheres
    planes: Planes
    cylinders: Cylinders
    point_lights: PointLights
    directional_lights: DirectionalLights
    sphere_lights: SphereLights
    environment: Environment
    diffuse: Diffuse
    mirror: Mirror
    dielectric: Dielectric
    translucent: Translucent
    structure: Structure = eqx.field(static=True)
    settings: RenderSettings = eqx.field(static=True)
    has_environment: bool = eqx.field(static=True, default=False)
    source: str = eqx.field(static=True, default="<dict>")
    # the translucent table that BSSRDF sampling uses instead of `translucent` (None:
    # sample from the current coefficients); see `with_frozen_sampling`
    frozen_sampling: Translucent | None = None
    # per-render tables of tabulated profiles (render._pbd.attach_tables fills it inside
    # the compiled render, before the chunk loop; None outside it)
    sss_tables: object = None

    # -- convenience for scripts -------------------------------------------------------
    def with_settings(self, **changes) -> "Scene":
        """A copy with render settings changed (spp, max_depth, seed, sampler, ...)."""
        from ._loader import validate_settings

        settings = validate_settings(self.settings.replace(**changes), self.source)
        return _replace_static(self, settings=settings)

    def with_camera(self, **changes) -> "Scene":
        """A copy with camera leaves changed, e.g. ``scene.with_camera(fov=30.0)``.
        width and height are structure and change the compiled program."""
        cam = self.camera
        static = {k: changes.pop(k) for k in ("width", "height") if k in changes}
        for key, value in changes.items():
            if key not in ("eye", "look_at", "up", "fov"):
                raise ValueError(f"camera has no key {key!r} (expected eye, look_at, up, fov, width, height)")
            old = getattr(cam, key)
            cam = eqx.tree_at(lambda c, k=key: getattr(c, k), cam, jnp.asarray(value, old.dtype).reshape(old.shape))
        if static:
            cam = Camera(cam.eye, cam.look_at, cam.up, cam.fov, static.get("width", cam.width), static.get("height", cam.height))
        return eqx.tree_at(lambda s: s.camera, self, cam)

    def with_frozen_sampling(self, freeze: bool = True) -> "Scene":
        """A copy whose BSSRDF sampling (probe radii, their pdf, single-scattering
        distances) uses the translucent coefficients as they are now, held fixed
        (``freeze=False`` undoes it).

        Sampling never carries a gradient, but by default it follows the current
        coefficients, so under a fixed key the sample positions move when sigma_a,
        sigma_s, g or ior change and the image is only piecewise smooth in them. With
        frozen sampling the samples stay put and the image is a smooth function of the
        coefficients (the estimator stays unbiased: sample and pdf come from the same
        frozen profile); what a fit needs. Changing coefficients with `with_material`
        afterwards leaves the frozen copy as it was."""
        if not freeze:
            return _replace_static(self, frozen_sampling=None)
        return _replace_static(self, frozen_sampling=jax.tree_util.tree_map(jax.lax.stop_gradient, self.translucent))

    def material_params(self, name: str) -> dict[str, Array]:
        """The numeric parameters of material `name` as a dict of arrays."""
        info = self.structure.material(name)
        table = getattr(self, info.mtype)
        return {f.name: getattr(table, f.name)[info.index] for f in dataclasses.fields(table)}

    def with_material(self, name: str, **values) -> "Scene":
        """A copy with parameters of material `name` replaced, e.g.
        ``scene.with_material("milk", sigma_a=[0.001, 0.002, 0.004])``.
        Recompiles nothing: only array leaves change."""
        from ._loader import check_material_values

        info = self.structure.material(name)
        table = getattr(self, info.mtype)
        valid = [f.name for f in dataclasses.fields(table)]
        for key, value in values.items():
            if key not in valid:
                raise ValueError(f"material {name!r} ({info.mtype}) has no parameter {key!r}; expected one of {valid}")
            check_material_values(info, key, value, self.source)
            old = getattr(table, key)
            new = old.at[info.index].set(jnp.asarray(value, old.dtype) * jnp.ones(old.shape[1:], old.dtype))
            table = eqx.tree_at(lambda t, k=key: getattr(t, k), table, new)
        return eqx.tree_at(lambda s: getattr(s, info.mtype), self, table)

    @property
    def dtype(self):
        return self.camera.eye.dtype


def _replace_static(scene: Scene, **changes) -> Scene:
    fields = {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene)}
    fields.update(changes)
    return Scene(**fields)


def empty(n: int, *shape: int, dtype=np.float32) -> np.ndarray:
    return np.zeros((n, *shape), dtype=dtype)
