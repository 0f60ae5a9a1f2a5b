import itertools
import os

# the command line, run in-process by tests, must not turn this process over to the
# user's persistent compilation cache (tests of the cache run subprocesses with their own)
os.environ.setdefault("GLASSMILK_NO_CACHE", "1")

import jax
import jax.random as jr
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def getkey():
    """A function returning a fresh PRNG key on every call, the same sequence in every test."""
    counter = itertools.count()
    base = jr.PRNGKey(0)
    return lambda: jr.fold_in(base, next(counter))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after each test module. Every XLA CPU executable
    holds memory mappings of its own; a process that keeps all of the suite's programs
    alive passes Linux's vm.max_map_count (65530 by default) and then crashes inside
    XLA's compiler (a segfault, not an error)."""
    yield
    jax.clear_caches()
