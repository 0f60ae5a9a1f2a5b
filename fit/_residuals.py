"""The residual function of a fit, in the shape of optimistix's optimise_diffeq example:
a pure ``residuals(params, args)`` where `params` holds the unconstrained unknowns (see
`_params`) and `args` everything else (scenes, targets, masks, fixed keys).

    r_t = w_t * (e_t * render(scene_t(params), key_t) - target_t),   w_t = mask_t / mean(target_t over mask_t)

flattened and concatenated over the targets t. Dividing by the target's mean makes the
residuals relative (dimensionless, independent of the light level), which is what the
solvers' `rtol`/`atol` see; it does not change the minimiser or the standard errors.
`e_t` = exp(log_exposure[t]) when exposures are fitted, else 1; with the nuisances of a
photograph (`fit._nuisance`) the render also carries per-light scales and is multiplied
by per-channel white-balance gains.

The key of every render is fixed (common random numbers), so `residuals` is a
deterministic function of `params`. Its derivatives are those of `render.render`:
`jax.jvp` (forward mode, what Levenberg-Marquardt and Gauss-Newton use) and `jax.grad`
both work.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

import render
from render import Scene

from ._nuisance import Nuisances
from ._params import apply_params


class FitArgs(eqx.Module):
    """The fixed inputs of `residuals`.

    - `scenes`: the distinct scenes rendered (often one); `keys`: their fixed random keys.
    - `scene_of`: for each target, the index of its scene in `scenes` (static).
    - `targets`: linear RGB images (H, W, 3), one per target.
    - `weights`: (H, W, 1) per target: mask / mean(target over the mask).
    - `materials`: names of the fitted materials (static); `fit_exposure` (static).
    """

    scenes: tuple[Scene, ...]
    keys: tuple[Array, ...]
    targets: tuple[Float[Array, "h w 3"], ...]
    weights: tuple[Float[Array, "h w 1"], ...]
    scene_of: tuple[int, ...] = eqx.field(static=True)
    materials: tuple[str, ...] = eqx.field(static=True)
    fit_exposure: bool = eqx.field(static=True, default=False)
    # exposure, white balance and light scales of a photograph (`fit._nuisance`); when
    # given it carries the exposure too, and `fit_exposure` is not consulted
    nuisances: Nuisances | None = eqx.field(static=True, default=None)


def model_images(params, args: FitArgs) -> tuple[Array, ...]:
    """The model image of every target: exposure x render of its scene with `params`."""
    nz = args.nuisances
    scenes = args.scenes if nz is None else tuple(nz.apply_to_scene(s, params) for s in args.scenes)
    renders = [render.render(apply_params(s, params, args.materials), k) for s, k in zip(scenes, args.keys)]
    out = []
    for t, i in enumerate(args.scene_of):
        img = renders[i]
        if nz is not None:
            img = nz.apply_to_image(img, params, t)
        elif args.fit_exposure:
            img = img * jnp.exp(params["log_exposure"][t])
        out.append(img)
    return tuple(out)


def residuals(params, args: FitArgs) -> Float[Array, " n"]:
    """Masked relative residuals (model - target) / mean(target), flattened over every
    target (masked-out pixels give 0), in the dtype of `params` (the solvers need the
    residuals and the unknowns in one dtype; the scene may render in float32)."""
    imgs = model_images(params, args)
    dt = jax.tree_util.tree_leaves(params)[0].dtype
    return jnp.concatenate([(w * (img - tgt)).ravel() for img, tgt, w in zip(imgs, args.targets, args.weights)]).astype(dt)


# --- scalar losses for the minimisation option (BFGS) -------------------------------------


def huber(r, delta):
    """Huber's rho: r^2 / 2 for |r| <= delta, delta (|r| - delta / 2) beyond (quadratic near
    0, linear in the tails: outliers weigh like |r|)."""
    a = jnp.abs(r)
    return jnp.where(a <= delta, 0.5 * r * r, delta * (a - 0.5 * delta))


def cauchy(r, c):
    """Cauchy (Lorentzian) rho: (c^2 / 2) log(1 + (r / c)^2) (outliers weigh like log|r|)."""
    return 0.5 * c * c * jnp.log1p((r / c) ** 2)


def l2(r, _scale):
    return 0.5 * r * r


LOSSES = {"l2": l2, "huber": huber, "cauchy": cauchy}


def scalar_loss(params, args: tuple[FitArgs, str, float]):
    """sum rho(r) over the residuals, rho from `LOSSES` with scale `loss_scale` (in the
    relative units of the residuals). For `optimistix.minimise`."""
    fargs, loss, scale = args
    return jnp.sum(LOSSES[loss](residuals(params, fargs), scale))
