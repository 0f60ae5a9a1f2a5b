"""Tracing the render without nested jits.

Much of `jax.numpy` is written as small jitted functions (`jnp.where`, `jnp.clip`, every
arithmetic operator on a tracer through its ufunc). Inside a traced program each call
becomes a nested `jit` that every enclosing `vmap` batches again (the inner program is
re-traced per batching level) and that the lowering then inlines: under the render's
three nested `vmap`s (rays, probe points, lights) most of the tracing time went there.
`inlined(f)` traces f with those calls made as plain Python (`jax.disable_jit`), which
stages the same primitives without the nested programs; XLA inlined them anyway, so the
compiled program computes the same image (tests/test_staging.py checks it bit for bit).

`jax.disable_jit` would also run loops in Python (a `lax.scan` unrolled), so every loop
under an `inlined` function is staged through the wrappers here (`scan`, `fori_loop`,
`while_loop`), which stage the loop as a loop and trace its body `inlined` again. A
`lax.cond` needs none: with a traced predicate it is staged whatever the setting.

`hold(x)` materialises a value that many fusions consume. XLA's CPU fusion duplicates a
cheap elementwise producer into every fusion that reads it: the counter-based random
numbers' integer hash was compiled into 33 fusions of glass_sphere's program and 67-72 of
the translucent scenes', a probe ray's start point and axes into about 25 of the dipole's
shading. An optimisation barrier does not stop it (XLA's CPU pipeline
removes barriers before fusion); the result of a conditional is a buffer, which its
consumers read. So `hold` passes its value through a `lax.cond` whose two branches both
return it, on a predicate XLA cannot fold: the render's seed (`holding`, set around the
per-chunk function), unbatched under the render's `vmap`s so that the conditional stays a
conditional. The image is the same up to float32 rounding (XLA fuses the arithmetic
differently); the programs hold 7-40 % less LLVM IR, XLA compiles glass_sphere,
milk_sphere and glass_of_milk in 0.56-0.87x the time and they render in 0.56-1.02x
(benchmarks/held_values.py; docs/benchmarks.md "Held values").
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp

ENABLED = True
"""Whether `inlined` takes effect (read at trace time; False traces the nested jits as
before, which tests/test_staging.py compares against)."""


def inlined(f):
    """f traced with nested jits called as plain functions (see the module docstring)."""

    @functools.wraps(f)
    def g(*args, **kwargs):
        if not ENABLED:
            return f(*args, **kwargs)
        with jax.disable_jit():
            return f(*args, **kwargs)

    return g


def scan(f, init, xs=None, length=None, **kwargs):
    """`jax.lax.scan`, staged as a loop even under `inlined`, its body `inlined`."""
    with jax.disable_jit(False):
        return jax.lax.scan(inlined(f), init, xs, length=length, **kwargs)


def fori_loop(lower, upper, body, init):
    """`jax.lax.fori_loop`, staged as a loop even under `inlined`, its body `inlined`."""
    with jax.disable_jit(False):
        return jax.lax.fori_loop(lower, upper, inlined(body), init)


def while_loop(cond, body, init):
    """`jax.lax.while_loop`, staged as a loop even under `inlined`, both functions `inlined`."""
    with jax.disable_jit(False):
        return jax.lax.while_loop(inlined(cond), inlined(body), init)


HOLD = True
"""Whether `hold` takes effect (read at trace time; tests/test_staging.py compares the
image with and without)."""

_TOKENS: list = []


@contextlib.contextmanager
def holding(token):
    """Within this block (while tracing the render), `hold` materialises values. `token`
    is a runtime uint32 scalar that no `vmap` inside the block batches (the render's
    seed): the predicate of the conditionals, which XLA cannot fold."""
    _TOKENS.append(token)
    try:
        yield
    finally:
        _TOKENS.pop()


def hold(tree):
    """`tree` unchanged, computed once into memory rather than recomputed inside each
    fusion that consumes it (see the module docstring). Outside `holding`, inside
    `unheld`, or with `HOLD` False, `tree` itself."""
    if not HOLD or not _TOKENS or _TOKENS[-1] is None:
        return tree
    return _held(jnp.asarray(_TOKENS[-1]).astype(jnp.uint32), tree)


@jax.custom_jvp
def _held(token, tree):
    # both branches give the value; the false one through a barrier, since JAX prunes a
    # conditional's outputs that both branches forward unchanged (XLA removes the barrier)
    return jax.lax.cond(token != jnp.uint32(0x9E3779B9), lambda x: x, jax.lax.optimization_barrier, tree)


@functools.partial(_held.defjvp, symbolic_zeros=True)
def _held_jvp(primals, tangents):
    """The primal held, its tangent passed on as it is: derivatives (forward or reverse)
    carry no conditional of their own. Differentiated through the conditional, a test
    of value_and_grad of a translucent render took 1.8x the time (272 s against 152 s
    without holds, both under load: test_extremes.py::
    test_translucent_extremes_finite_values_and_gradients[float32-0.01-0.05-0.1]); with
    this rule 31 s against 32 s, run side by side.

    Zero tangents stay symbolic (`symbolic_zeros=True`): a value that does not depend
    on the parameters (a random number, a flag) keeps no tangent at all, as it had
    without the hold. Instantiated, its zero met the guarded extremes downstream as
    0 * inf (the derivative of a square root at 0): fit Jacobians got NaN rows."""
    token, tree = primals
    return _held(token, tree), tangents[1]


def unheld(f):
    """f traced with `hold` off: for a loop body that runs many iterations on a few lanes
    (the random walk's), where each conditional's fixed cost per iteration outweighs what
    it saves (milk_sphere's walk rendered in 1.18x the time with its values held, and
    compiled in 1.05x: benchmarks/held_values.py)."""

    @functools.wraps(f)
    def g(*args, **kwargs):
        with holding(None):
            return f(*args, **kwargs)

    return g
