"""The `glassmilk` command line: one module per subcommand (render, bench, trace, fit,
presets), the helpers they share in `glassmilk.common`, and `glassmilk.__main__`, the
entry point (``glassmilk ...``, ``python -m glassmilk ...``).

It builds on the `render`, `fit` and `dipole` packages, which never import it. Importing
it costs nothing: JAX starts only once a command has checked its flags and scene file.
"""


def _version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("glassmilk")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0.1.0"


__version__ = _version()
