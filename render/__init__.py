"""Forward rendering of glass, water, milk and marble: scenes, geometry, transport."""

from ._integrator import render as render
from ._loader import (
    DipoleValidityWarning as DipoleValidityWarning,
    SceneError as SceneError,
    load_scene as load_scene,
    scene_from_dict as scene_from_dict,
)
from ._scene import RenderSettings as RenderSettings, Scene as Scene
