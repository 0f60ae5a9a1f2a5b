"""Physics of light in translucent media on plain arrays: Fresnel terms and the dipole BSSRDF.

Nothing here knows about rays, cameras or images.
"""

from ._fresnel import (
    fresnel_dielectric as fresnel_dielectric,
    fresnel_reflectance as fresnel_reflectance,
    fresnel_transmittance as fresnel_transmittance,
)
