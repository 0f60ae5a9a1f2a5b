"""The error type of the fit package."""

from __future__ import annotations


class FitError(ValueError):
    """Bad input to a fit: a target or mask image that does not suit the scene, an unknown
    or non-translucent material, an invalid option. The message names the file or the
    option and says what was expected. A `ValueError`, so ``glassmilk fit`` exits with
    status 2."""
