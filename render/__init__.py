"""Forward rendering of glass, water, milk and marble: scenes, geometry, transport."""

from . import distributed as distributed
from ._image_io import ImageError as ImageError, read_image as read_image, write_image as write_image
from ._integrator import render as render
from ._loader import (
    DipoleValidityWarning as DipoleValidityWarning,
    SceneError as SceneError,
    SceneWarning as SceneWarning,
    load_scene as load_scene,
    scene_from_dict as scene_from_dict,
)
from ._scene import RenderSettings as RenderSettings, Scene as Scene
from ._trace import trace_pixel as trace_pixel, trace_ray as trace_ray
