"""Physics of light in translucent media on plain arrays: Fresnel terms and the dipole BSSRDF.

Nothing here knows about rays, cameras or images. Conventions: eta = n_inside / n_outside;
coefficients in 1/mm, distances in mm, R_d(r) and area densities in 1/mm^2; per-channel
parameters are RGB arrays of shape (3,). Functions are written for one sample and lift
with `jax.vmap`.

Names are imported on first use (PEP 562), so that `import dipole` costs nothing and the
preset table (`dipole.preset_table()`, plain NumPy) is readable without JAX.
"""

import importlib

_NAMES = {
    "_fresnel": (
        "boundary_term", "diffuse_fresnel", "diffuse_fresnel_reflectance", "diffuse_fresnel_reflectance_fit",
        "fresnel_dielectric", "fresnel_moment", "fresnel_reflectance", "fresnel_transmittance",
    ),
    "_pbd": (
        "PBDRows", "PBDSampler", "PBDTable", "beam_diffusion_ms", "beam_diffusion_ss", "pbd_max_radius",
        "pbd_profile", "pbd_profile_rows", "pbd_radius_pdf", "pbd_radius_pdf_rows", "pbd_rows", "pbd_sample_radius",
        "pbd_sample_radius_rows", "pbd_sampler", "pbd_table", "pbd_tables",
    ),
    "_medium": (
        "balance_step", "channel_densities", "free_flight_pass_probability", "free_flight_pdf", "pass_weight",
        "phase_pdf", "phase_weight", "sample_channel", "sample_free_flight", "sample_phase_cosine", "scatter_weight",
    ),
    "_materials": ("Preset", "UnknownPresetError", "preset", "presets", "validity_notes"),
    "_table": ("ALBEDO_THRESHOLD", "PresetRow", "preset_table", "preset_units"),
    "_profile": ("DipoleCoefficients", "dipole_coefficients", "profile", "total_diffuse_reflectance"),
    "_sampling": (
        "RADIUS_CDF_MAX", "DipoleSampler", "dipole_radius_pdf_rows", "dipole_sample_radius_rows", "dipole_sampler",
        "max_radius", "radius_cdf", "radius_pdf", "sample_radius", "truncated_diffuse_reflectance",
    ),
    "_single": (
        "henyey_greenstein", "refracted_exit_distance", "sample_henyey_greenstein", "sample_scatter_distance",
        "scatter_distance_pdf", "single_scattering",
    ),
}
_MODULE_OF = {name: module for module, names in _NAMES.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
