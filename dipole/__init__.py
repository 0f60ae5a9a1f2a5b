"""Physics of light in translucent media on plain arrays: Fresnel terms and the dipole BSSRDF.

Nothing here knows about rays, cameras or images. Conventions: eta = n_inside / n_outside;
coefficients in 1/mm, distances in mm, R_d(r) and area densities in 1/mm^2; per-channel
parameters are RGB arrays of shape (3,). Functions are written for one sample and lift
with `jax.vmap`.
"""

from ._fresnel import (
    boundary_term as boundary_term,
    diffuse_fresnel as diffuse_fresnel,
    diffuse_fresnel_reflectance as diffuse_fresnel_reflectance,
    diffuse_fresnel_reflectance_fit as diffuse_fresnel_reflectance_fit,
    fresnel_dielectric as fresnel_dielectric,
    fresnel_reflectance as fresnel_reflectance,
    fresnel_transmittance as fresnel_transmittance,
)
from ._materials import (
    ALBEDO_THRESHOLD as ALBEDO_THRESHOLD,
    Preset as Preset,
    UnknownPresetError as UnknownPresetError,
    preset as preset,
    presets as presets,
    validity_notes as validity_notes,
)
from ._profile import (
    DipoleCoefficients as DipoleCoefficients,
    dipole_coefficients as dipole_coefficients,
    profile as profile,
    total_diffuse_reflectance as total_diffuse_reflectance,
)
from ._sampling import (
    RADIUS_CDF_MAX as RADIUS_CDF_MAX,
    max_radius as max_radius,
    radius_cdf as radius_cdf,
    radius_pdf as radius_pdf,
    sample_radius as sample_radius,
    truncated_diffuse_reflectance as truncated_diffuse_reflectance,
)
from ._single import (
    henyey_greenstein as henyey_greenstein,
    refracted_exit_distance as refracted_exit_distance,
    sample_henyey_greenstein as sample_henyey_greenstein,
    sample_scatter_distance as sample_scatter_distance,
    scatter_distance_pdf as scatter_distance_pdf,
    single_scattering as single_scattering,
)
from ._medium import (
    balance_step as balance_step,
    channel_densities as channel_densities,
    free_flight_pass_probability as free_flight_pass_probability,
    free_flight_pdf as free_flight_pdf,
    pass_weight as pass_weight,
    phase_pdf as phase_pdf,
    phase_weight as phase_weight,
    sample_channel as sample_channel,
    sample_free_flight as sample_free_flight,
    sample_phase_cosine as sample_phase_cosine,
    scatter_weight as scatter_weight,
)
