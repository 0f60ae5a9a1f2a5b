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
"""

from __future__ import annotations

import functools

import jax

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
