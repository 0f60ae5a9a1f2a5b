"""Typed scene pytrees: static structure apart from traced numeric leaves.

Structure (which shapes of which kind, which material each uses, priorities, image size,
sample counts, max_depth) is static: changing it compiles a new program. Everything
numeric (positions, radii, colours, ior, sigma_a, sigma_s, g, light powers) is an array
leaf: changing it re-uses the compiled render, and `jax.grad` / `jax.jvp` flow through it.

Shapes and materials are batched by kind (all spheres in one `Spheres` with
``center: (N, 3)``), and the Python loop over the handful of kinds unrolls at trace time.

This module holds the static part in plain Python (the loader validates a scene file
with it before JAX is imported); the array pytrees (`Scene`, `Camera`, `Spheres`, ...)
live in `render._scene_tree` and are importable from here too (loaded on first use).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

SHAPE_KINDS = ("sphere", "plane", "cylinder")
MATERIAL_TYPES = ("diffuse", "mirror", "dielectric", "translucent")
SAMPLERS = ("independent", "stratified", "cmj")
BRANCHING = ("random", "tree")
TRANSLUCENT_MODELS = ("dipole", "pbd", "random_walk")
"""Models of a translucent material: the J01 dipole (+ J01 single scattering), photon
beam diffusion (tabulated multiple + single scattering, `dipole.pbd_profile`) and the
random walk (a participating medium behind a smooth dielectric boundary, render._random_walk)."""
MODEL_CHOICES = TRANSLUCENT_MODELS + ("auto",)
"""What a scene file's `model` key (and `sss_model=`) may say: a model, or "auto" (the
loader picks one per material, render._auto)."""
TRANSPORTS = ("whitted", "path")
MIS = ("power", "balance", "nee", "bsdf")


@dataclasses.dataclass(frozen=True)
class ShapeInfo:
    """Static description of one shape: where its numbers live and what it is made of."""

    kind: str  # one of SHAPE_KINDS
    index: int  # row in the batch of its kind
    material: str  # material name
    mtype: str  # material type
    mindex: int  # row in the batch of its material type
    priority: int


@dataclasses.dataclass(frozen=True)
class MaterialInfo:
    name: str
    mtype: str
    index: int
    has_checker: bool = False
    single_scattering: bool = True
    preset: str | None = None
    # model of a translucent material (TRANSLUCENT_MODELS): "dipole" or "pbd" (a BSSRDF at
    # the surface) or "random_walk" (a participating medium behind a smooth dielectric boundary)
    model: str = "dipole"
    # where the model was chosen by model = "auto": a render._auto.ModelChoice (the model,
    # the measured rule behind it); outside equality and hashing, so two scenes whose
    # materials chose the same models share their compiled program
    choice: object = dataclasses.field(default=None, compare=False, repr=False)


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """Static render configuration; every field changes the compiled program."""

    spp: int = 16
    max_depth: int = 8
    light_samples: int = 1
    sss_samples: int = 16
    # single-scattering samples per translucent hit; None: sss_samples
    single_samples: int | None = None
    seed: int = 0
    sampler: Literal["independent", "stratified", "cmj"] = "cmj"
    branching: Literal["random", "tree"] = "random"
    # camera rays per chunk; None ("auto" in a scene file): picked from the scene's ray
    # queries per camera ray by render._integrator.auto_chunk_size (on the CPU: 128 for
    # glass_sphere, 16 for the milk scenes, at least 64 with random-walk media)
    chunk_size: int | None = None
    # "whitted": a diffuse surface ends the path with next-event estimation; "path": it
    # also samples its BSDF and the path goes on (render._path)
    transport: Literal["whitted", "path"] = "whitted"
    # with transport "path": how light sampling and BSDF sampling are combined at diffuse
    # surfaces for sphere lights and the environment ("power" or "balance" heuristic;
    # "nee" or "bsdf": one strategy alone)
    mis: Literal["power", "balance", "nee", "bsdf"] = "power"
    # hard cap on the scattering events of one path in random-walk media; a path that
    # reaches it is dropped and its throughput counted (render(..., aovs=True)["walk_capped"])
    walk_events: int = 4096
    # next-event estimation to sphere lights and the environment from the scattering
    # vertices of random-walk media through their refracting boundary (render._random_walk);
    # False (default): those lights are found only by the paths that leave the medium. On
    # a 2-core CPU it cuts milk_sphere's noise per sample 2.9x but costs 35x per event,
    # so the same noise comes 4.4x later with it (docs/benchmarks.md)
    walk_nee: bool = False

    def replace(self, **changes) -> "RenderSettings":
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Structure:
    shapes: tuple[ShapeInfo, ...]
    materials: tuple[MaterialInfo, ...]

    def material(self, name: str) -> MaterialInfo:
        for m in self.materials:
            if m.name == name:
                return m
        names = ", ".join(m.name for m in self.materials)
        raise ValueError(f"unknown material {name!r}; the scene has: {names}")

    def model_choices(self) -> dict:
        """{material name: render._auto.ModelChoice} for every translucent material whose
        model was chosen by ``model = "auto"`` (or ``sss_model="auto"``): the model, the
        medium's reduced albedo and optical size, the kind of boundary, the expected error
        of each model and the tolerance; ``choice.line()`` is what the command line prints."""
        return {m.name: m.choice for m in self.materials if m.choice is not None}

    @property
    def kinds_count(self) -> dict[str, int]:
        return {k: sum(s.kind == k for s in self.shapes) for k in SHAPE_KINDS}

    def has(self, mtype: str) -> bool:
        return any(s.mtype == mtype for s in self.shapes)

    def has_bssrdf(self) -> bool:
        """Whether some shape is made of a translucent material shaded at its surface (a
        BSSRDF model: the dipole or PBD), rather than by a random walk inside."""
        return self.has_model("dipole") or self.has_model("pbd")

    def has_model(self, model: str) -> bool:
        """Whether some shape is made of a translucent material of this model."""
        models = {m.name: m.model for m in self.materials if m.mtype == "translucent"}
        return any(s.mtype == "translucent" and models[s.material] == model for s in self.shapes)

    @property
    def medium_shapes(self) -> tuple[int, ...]:
        """Global ids of shapes that bound a medium a ray can be inside."""
        return tuple(i for i, s in enumerate(self.shapes) if s.mtype in ("dielectric", "translucent"))


MAX_PATH_IDS = 2**32
"""Path ids (pixel index * spp + sample) are uint32: width * height * spp must stay below."""


def check_path_ids(width: int, height: int, spp: int) -> None:
    """Raise ValueError if width * height * spp camera samples cannot each have a path id."""
    n = int(width) * int(height) * int(spp)
    if n >= MAX_PATH_IDS:
        raise ValueError(
            f"{width}x{height} at {spp} spp is {n:.3g} camera samples; at most 2^32 - 1 = "
            f"{MAX_PATH_IDS - 1:.4g} fit this renderer's 32-bit path ids: lower the resolution or spp "
            f"(render several images with different seeds and average them for more samples)")



# the array pytrees, imported from render._scene_tree on first use (PEP 562), so that
# `from ._scene import Scene` keeps working and importing this module needs no JAX
_TREE_NAMES = ("Camera", "Spheres", "Planes", "Cylinders", "PointLights", "DirectionalLights", "SphereLights",
               "Environment", "Diffuse", "Mirror", "Dielectric", "Translucent", "Scene", "_replace_static", "empty")


def __getattr__(name: str):
    if name in _TREE_NAMES:
        from . import _scene_tree

        return getattr(_scene_tree, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
