"""Small numerical helpers shared by the dipole modules (dtype handling, guarded maths)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike


def as_float(*xs: ArrayLike) -> tuple[Array, ...]:
    """Cast the arguments to one common floating dtype, following the inputs.

    float32 inputs stay float32 (Python scalars are weakly typed and do not promote
    them); integer-only or Python-scalar inputs get JAX's default float. Lists and
    tuples are converted with `jnp.asarray` first.
    """
    xs = tuple(jnp.asarray(x) if isinstance(x, (list, tuple)) else x for x in xs)
    dtype = jnp.result_type(*xs, float)
    return tuple(jnp.asarray(x, dtype=dtype) for x in xs)


def safe_sqrt(x: Array) -> Array:
    """sqrt(x) for x > 0 and 0 otherwise, with a finite (zero) gradient at x <= 0.

    Double-where pattern: the unused branch never sees a non-positive argument, so
    no inf/NaN flows back through `jnp.where` (jax-md ``util.safe_mask``).
    """
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1)), 0)


def safe_log(x: Array) -> Array:
    """log(x) for x > 0 and -inf otherwise, with a finite (zero) gradient at x <= 0."""
    positive = x > 0
    return jnp.where(positive, jnp.log(jnp.where(positive, x, 1)), -jnp.inf)


def check_fdr(fdr: str) -> None:
    """Reject an unknown ``fdr`` option at trace time (it is a static Python string)."""
    if fdr not in ("exact", "fit"):
        raise ValueError(
            f"fdr must be 'exact' (Gauss-Legendre quadrature) or 'fit' (polynomial "
            f"fits of J01 / d'Eon-Irving), got {fdr!r}."
        )
