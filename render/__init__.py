"""Forward rendering of glass, water, milk and marble: scenes, geometry, transport.

Names are imported on first use (PEP 562): `render.load_scene` and `render.check_scene`
validate a scene file without importing JAX; `render.render` and `render.Scene` bring it in.
"""

import importlib

_NAMES = {
    "_integrator": ("render", "AOVS", "COMPONENTS"),
    "_blocks": ("BlockRender", "resolve_devices"),
    "_loader": ("DipoleValidityWarning", "SceneError", "SceneWarning", "check_scene", "load_scene", "scene_from_dict"),
    "_scene": ("RenderSettings", "check_path_ids"),
    "_sampling": ("key_from_seed",),
    "_scene_tree": ("Scene",),
    "_bench": ("BenchResult", "bench", "format_result"),
    "_trace": ("camera_sample_ray", "format_tree", "plot_tree", "trace_pixel", "trace_ray"),
    "_image_io": ("ImageError", "read_exr_layers", "read_image", "srgb_decode", "srgb_encode", "write_exr_layers",
                  "write_image"),
}
_SUBMODULES = ("distributed",)  # public modules, imported on first use too
_MODULE_OF = {name: module for module, names in _NAMES.items() for name in names}
__all__ = sorted([*_MODULE_OF, *_SUBMODULES])


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
