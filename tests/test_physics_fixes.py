"""Light crossing dielectric interfaces on its way to and from a translucent object,
against closed forms for flat walls (parallel interfaces), where the renderer's straight
shadow rays are exact; and index-matched surfaces, which are no interface for shadow rays.

Every expected value here is computed in this file from Snell's law and the unpolarised
Fresnel equations (Born & Wolf, Principles of Optics, sec. 1.5.2), independently of
`dipole`'s Fresnel.
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from render._bssrdf import irradiance_in
from render._geometry import layout
from render._media import media_table

F64 = jnp.float64
N_MILK, N_GLASS, N_WATER = 1.3, 1.5, 1.33
SIGMA_A = [0.01, 0.02, 0.05]  # 1/mm
SIGMA_S = [1.0, 1.5, 2.0]  # 1/mm, unreduced
G = 0.5


def fresnel_t(sin_1, n1, n2):
    """Unpolarised Fresnel transmittance for light going from index n1 into n2 at the
    angle whose sine in n1 is sin_1; 0 past the critical angle."""
    sin_2 = n1 * sin_1 / n2
    if sin_2 >= 1:
        return 0.0
    c1, c2 = math.sqrt(1 - sin_1**2), math.sqrt(1 - sin_2**2)
    rs = (n1 * c1 - n2 * c2) / (n1 * c1 + n2 * c2)
    rp = (n2 * c1 - n1 * c2) / (n2 * c1 + n1 * c2)
    return 1 - 0.5 * (rs * rs + rp * rp)


def stack_t(sin_0, indices):
    """Transmittance through parallel interfaces, indices from the light's medium on:
    Snell's invariant n sin(theta) is carried through every layer."""
    inv = indices[0] * sin_0
    t = 1.0
    for n1, n2 in zip(indices[:-1], indices[1:]):
        t *= fresnel_t(inv / n1, n1, n2)
    return t


def hg(cos_theta, g):
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos_theta) ** 1.5)


def plane(y, normal_y, material, priority):
    return {"type": "plane", "point": [0, y, 0], "normal": [0, normal_y, 0], "material": material,
            "priority": priority}


def direction(theta_deg, towards_x):
    """Unit vector at theta from +y in the x-y plane, on the +x (towards_x=1) or -x side."""
    t = math.radians(theta_deg)
    return np.array([towards_x * math.sin(t), math.cos(t), 0.0])


MILK = {"type": "translucent", "sigma_a": SIGMA_A, "sigma_s": SIGMA_S, "g": G, "ior": N_MILK}
# every single-scattering case shares one scene structure (one compilation): the milk
# half-space y < 0 and a dielectric half-space over it, whose index and side vary
COVERS = {
    "air": (plane(0.5, 1.0, "cover", 1), 1.0),  # an index-1 layer: milk in air
    "glass layer": (plane(0.5, 1.0, "cover", 1), N_GLASS),  # glass between y = 0 and 0.5
    "glass above": (plane(-1.0, -1.0, "cover", 1), N_GLASS),  # glass for y > -1: camera and light in it
}


@functools.lru_cache(maxsize=None)
def single_image(cover, view, light, fov=2.0, dist=50.0):
    """The single-scattering view (16x16, 4 spp x 32 samples) of the milk under `cover`,
    the camera `dist` from the origin at `view` degrees on the +x side, a directional
    light (irradiance 1) at `light` degrees on the -x side; returns the per-channel mean
    over the pixels and its standard error (the pixels are independent)."""
    shape, ior = COVERS[cover]
    d = {"camera": {"eye": (dist * direction(view, 1)).tolist(), "look_at": [0, 0, 0], "up": [0, 0, 1], "fov": fov,
                    "width": 16, "height": 16},
         "lights": [{"type": "directional", "direction": (-direction(light, -1)).tolist(), "irradiance": 1.0}],
         "materials": {"milk": MILK, "cover": {"type": "dielectric", "ior": ior}},
         "shapes": [plane(0.0, 1.0, "milk", 2), shape]}
    scene = render.scene_from_dict(d, dtype=F64, spp=4, sss_samples=1, single_samples=32, light_samples=1,
                                   branching="tree", max_depth=1)
    px = np.asarray(render.render(scene, aovs=True)["single"], np.float64).reshape(-1, 3)
    return px.mean(0), px.std(0, ddof=1) / math.sqrt(px.shape[0])


def single_closed_form(view, light, view_stack, light_stack):
    """J01 planar single scattering (estimator 1 of the formula sheet: the integral over
    the distance in closed form) of the milk half-space, per RGB channel, irradiance 1.
    The view ray arrives at `view` degrees in the first medium of `view_stack`, the
    light at `light` degrees (from the other side) in the first medium of `light_stack`;
    the stacks list the indices of the parallel layers down to the milk."""
    n_c, n_l = view_stack[0], light_stack[0]
    sin_o = n_c * math.sin(math.radians(view)) / N_MILK  # the refracted view ray inside
    sin_i = n_l * math.sin(math.radians(light)) / N_MILK  # the refracted light inside
    cos_o, cos_i = math.sqrt(1 - sin_o**2), math.sqrt(1 - sin_i**2)
    # propagation directions in the x-y plane: light in (+sin_i, -cos_i), scattered light
    # out towards the camera (+sin_o, +cos_o)
    cos_phase = sin_i * sin_o - cos_i * cos_o
    sigma_s, sigma_t = np.array(SIGMA_S), np.array(SIGMA_A) + np.array(SIGMA_S)
    # scatter depth s cos_o; the light leg inside is depth / cos_i long
    integral = 1 / (sigma_t * (1 + cos_o / cos_i))
    # solid angle inside per solid angle of the light's direction: n^2 cos dw is invariant
    jacobian = (n_l / N_MILK) ** 2 * math.cos(math.radians(light)) / cos_i
    fresnel = stack_t(math.sin(math.radians(view)), view_stack) * stack_t(math.sin(math.radians(light)), light_stack)
    return sigma_s * integral * hg(cos_phase, G) * fresnel * jacobian


@pytest.mark.parametrize("view, light", [(0.0, 0.0), (35.0, 50.0)])
def test_single_scattering_under_a_glass_layer_differs_from_air_by_the_fresnel_factors(view, light):
    """Milk under a flat glass layer against the same milk in air. Through parallel
    interfaces the angles inside the milk are the ones from air, so the single-scattering
    integral is the same and only the Fresnel transmittances differ: air->glass and
    glass->milk on both legs, against air->milk (the n^2 of the glass cancels: the camera
    in air sees the radiance in air)."""
    m_air, e_air = single_image("air", view, light)
    m_glass, e_glass = single_image("glass layer", view, light)
    so, sl = math.sin(math.radians(view)), math.sin(math.radians(light))
    expected = (stack_t(so, [1.0, N_GLASS, N_MILK]) * stack_t(sl, [1.0, N_GLASS, N_MILK])
                / (stack_t(so, [1.0, N_MILK]) * stack_t(sl, [1.0, N_MILK])))
    ratio = m_glass / m_air
    err = ratio * np.hypot(e_air / m_air, e_glass / m_glass)
    assert np.all(m_air > 0)
    np.testing.assert_array_less(np.abs(ratio - expected), 4 * err + 1e-4)


@pytest.mark.parametrize("view, light", [(40.0, 0.0), (35.0, 50.0)])
def test_single_scattering_matches_the_planar_closed_form_in_air_and_under_glass(view, light):
    """Camera and light in air, the milk bare (where the radiance factor is 1 / ior^2)
    and under a glass layer (where it is still 1 / ior^2)."""
    for cover, stack in (("air", [1.0, N_MILK]), ("glass layer", [1.0, N_GLASS, N_MILK])):
        m, e = single_image(cover, view, light)
        expected = single_closed_form(view, light, stack, stack)
        np.testing.assert_array_less(np.abs(m - expected), 4 * e + 1e-4 * expected, err_msg=cover)


@pytest.mark.parametrize("light_in", ["glass", "air"])
@pytest.mark.parametrize("view", [55.0, 59.0])
def test_single_scattering_seen_from_glass_near_the_critical_angle(view, light_in):
    """A camera inside glass looks at milk at 55-59 degrees, close to the glass-to-milk
    critical angle (60.1 degrees), where the view leg's Fresnel transmittance falls
    steeply (0.69 at 59 degrees) while the light leg's, at normal incidence, is 0.995:
    each leg needs its own relative index. The light comes from straight above, inside
    the glass (a glass half-space over the milk) or in air (through a glass layer, with
    the camera inside the layer)."""
    if light_in == "glass":
        m, e = single_image("glass above", view, 0.0, fov=0.2)
        light_stack = [N_GLASS, N_MILK]
    else:
        m, e = single_image("glass layer", view, 0.0, fov=0.2, dist=0.4)
        light_stack = [1.0, N_GLASS, N_MILK]
    expected = single_closed_form(view, 0.0, [N_GLASS, N_MILK], light_stack)
    np.testing.assert_array_less(np.abs(m - expected), 4 * e + 1e-4 * expected)


def flat_wall(light):
    """Milk under water under glass: planes at y = 0, 1, 2, a distant light at `light`
    degrees. Returns (scene, a function of the scene giving the irradiance E_t that the
    dipole sees at a point of the milk's surface)."""
    d = {"camera": {"eye": [0, 50, 0.0], "look_at": [0, 0, 0], "up": [0, 0, 1], "fov": 2, "width": 2, "height": 2},
         "lights": [{"type": "directional", "direction": (-direction(light, -1)).tolist(), "irradiance": 1.0}],
         "materials": {"milk": MILK, "glass": {"type": "dielectric", "ior": N_GLASS},
                       "water": {"type": "dielectric", "ior": N_WATER}},
         "shapes": [plane(0.0, 1.0, "milk", 3), plane(1.0, 1.0, "water", 2), plane(2.0, 1.0, "glass", 1)]}
    scene = render.scene_from_dict(d, dtype=F64)
    slot = int(np.flatnonzero(layout(scene.structure).file_index == 0)[0])
    x = jnp.asarray([0.3, 0.0, -0.2], F64)
    n = jnp.asarray([0.0, 1.0, 0.0], F64)

    def irradiance(s):
        return irradiance_in(s, media_table(s), x, n, slot, s.translucent.ior[0], jnp.zeros((0, 2), F64))

    return scene, irradiance


@pytest.mark.parametrize("light", [20.0, 40.0, 70.0, 85.0])
def test_irradiance_through_a_flat_wall_is_the_exact_stack_transmittance(light):
    """Milk under water under glass (flat, parallel interfaces), a distant light: the
    irradiance transmitted into the milk is E cos(theta) times the product of the
    Fresnel transmittances air->glass, glass->water, water->milk at the angles Snell's
    law gives in each layer (the transmitted irradiance E_t of the dipole, at a point
    of the milk's surface)."""
    scene, irradiance = flat_wall(light)
    E = jax.jit(irradiance)(scene)
    t = math.radians(light)
    expected = math.cos(t) * stack_t(math.sin(t), [1.0, N_GLASS, N_WATER, N_MILK])
    np.testing.assert_allclose(np.asarray(E), expected, rtol=1e-9)


def test_irradiance_through_a_flat_wall_has_the_closed_form_derivatives():
    """d E_t / d(index of glass, water, milk) at 70 degrees (forward mode) against
    central differences of the closed form."""
    scene, irradiance = flat_wall(70.0)
    assert np.allclose(np.asarray(scene.dielectric.ior), [N_GLASS, N_WATER])

    def e_of(iors):
        s = eqx.tree_at(lambda s: (s.dielectric.ior, s.translucent.ior), scene, (iors[:2], iors[2:]))
        return irradiance(s)[0]

    iors = jnp.asarray([N_GLASS, N_WATER, N_MILK], F64)
    J = np.asarray(jax.jit(jax.jacfwd(e_of))(iors))
    t = math.radians(70.0)

    def closed(v):
        return math.cos(t) * stack_t(math.sin(t), [1.0, *v])

    h = 1e-6
    fd = [(closed(np.asarray(iors) + h * e) - closed(np.asarray(iors) - h * e)) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-9)


def test_index_matched_cavity_poking_out_of_its_glass_casts_no_shadow():
    """A glass cylinder whose air cavity pokes out of its top into the room, over a
    diffuse floor, lit from the side: the part of the cavity in the room has the room's
    index and no absorption on both sides, so it is no interface and casts no shadow.
    The floor must look the same as with a cavity that ends inside the glass, where the
    protruding part would have cast a band (the camera sees the floor only, beside the
    glass's own shadow)."""

    def cups(cavity_height):
        d = {
            "camera": {"eye": [-5.75, 20.0, 0.0], "look_at": [-5.75, 0.0, 0.0], "up": [1.0, 0.0, 0.0],
                       "fov": float(np.degrees(2 * np.arctan(1.25 / 20))), "width": 40, "height": 40},
            "lights": [{"type": "directional", "direction": [-1.0, -0.5, 0.0], "irradiance": 1.0}],
            "materials": {"floor": {"type": "diffuse", "albedo": 0.5}, "glass": {"type": "dielectric", "ior": 1.5},
                          "air": {"type": "dielectric", "ior": 1.0}},
            "shapes": [
                {"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                {"type": "cylinder", "base": [0, 1.0, 0], "axis": [0, 1, 0], "radius": 1.0, "height": 1.0,
                 "material": "glass", "priority": 1},
                {"type": "cylinder", "base": [0, 1.2, 0], "axis": [0, 1, 0], "radius": 0.7, "height": cavity_height,
                 "material": "air", "priority": 2},
            ],
        }
        return render.scene_from_dict(d, dtype=F64, spp=4)

    poking = np.asarray(render.render(cups(1.6)))  # top at 2.8, 0.8 above the glass
    inside = np.asarray(render.render(cups(0.79)))  # top at 1.99, under the glass's top
    lit = 0.5 / math.pi * 0.5 / math.sqrt(1.25)  # albedo / pi * E cos(theta)
    # the floor where the protruding part's shadow would fall: x in [-6.3, -5] near the
    # light's plane z = 0 (image rows run along -x from x = -4.5, columns along +z)
    xs = -5.75 + (1 - 2 * (np.arange(40) + 0.5) / 40) * 1.25
    band = (xs > -6.2) & (xs < -5.1)
    np.testing.assert_allclose(inside[band][:, 18:22], lit, rtol=1e-6)  # lit without the protrusion
    np.testing.assert_allclose(poking, inside, rtol=0, atol=1e-9)


def test_an_index_one_solid_in_the_room_casts_no_shadow_and_glass_does():
    """A lone dielectric sphere over a diffuse floor, lit from straight above, the floor
    under it seen from the side (below the sphere): with index 1 and no absorption the
    sphere is no interface, and that floor is lit as everywhere (albedo / pi * E); with
    index 1.5 it lies in the Whitted model's black shadow."""

    def ball(ior):
        d = {"camera": {"eye": [5.0, 1.5, 2.0], "look_at": [5.0, 0, 0], "up": [0, 1.0, 0], "fov": 4.0, "width": 8,
                        "height": 8},
             "lights": [{"type": "directional", "direction": [0, -1.0, 0], "irradiance": 1.0}],
             "materials": {"floor": {"type": "diffuse", "albedo": 0.5}, "ball": {"type": "dielectric", "ior": ior}},
             "shapes": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                        {"type": "sphere", "center": [5.0, 3.0, 0], "radius": 1.0, "material": "ball"}]}
        return render.scene_from_dict(d, dtype=F64, spp=1)

    np.testing.assert_allclose(np.asarray(render.render(ball(1.0))), 0.5 / math.pi, rtol=1e-9)
    assert np.all(np.asarray(render.render(ball(1.5))) == 0)
