"""Reading and writing images (numpy, outside jit).

All pixel data handled by the renderer is *linear* Rec.709 radiance.  This module is the
only place where tone mapping / sRGB encoding happens:

* ``.exr``            float32 linear, written as is (times ``2**exposure``);
* ``.png``, ``.jpg``  8-bit sRGB: scaled by ``2**exposure``, clipped to [0, 1], encoded
                      with OpenImageIO's colour management ("linear" to "sRGB", the
                      IEC 61966-2-1 inverse EOTF) and rounded.

Reading inverts this: EXR/HDR are returned as stored, PNG/JPEG are decoded from sRGB to
linear with colour-science (`srgb_decode`).

The write's encoding is OpenImageIO's because colour-science takes 1-3 s to import (it
imports its plotting module, and matplotlib with it), most of a warm `glassmilk render`
that writes a PNG. OpenImageIO's transform (float32, with its own power function) is within
1e-5 of colour-science's exact `srgb_encode` (largest difference 9.8e-6, near the linear
toe, on a ramp of 2e6 values), so a stored code is round(255 x srgb_encode(x)) except
where that value lies within 0.003 of a half code, where it may be one code off (0.05 %
of the ramp's values; `tests/test_image_io.py`). Where an exact encoding matters, write an
EXR, or encode with `srgb_encode`.

Writes are atomic: the image is written to a temporary file in the target's
directory and moved onto the target with :func:`os.replace`, so an interrupted or failed
write never leaves a truncated image behind (an existing file is either replaced whole or
left untouched).

Every user-facing failure raises :class:`ImageError` (a :class:`ValueError`) whose
message names the file and what was expected.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping

import numpy as np
import OpenImageIO as oiio

__all__ = [
    "ImageError",
    "read_exr_layers",
    "read_image",
    "srgb_decode",
    "srgb_encode",
    "write_exr_layers",
    "write_image",
]

_WRITE_EXTENSIONS = (".exr", ".png", ".jpg", ".jpeg")
_READ_EXTENSIONS = (".exr", ".hdr", ".png", ".jpg", ".jpeg")
_LDR_EXTENSIONS = (".png", ".jpg", ".jpeg")
_JPEG_QUALITY = 95


class ImageError(ValueError):
    """An image could not be read or written; the message names the file."""


def _colour():
    """colour-science, imported on first use: importing it takes 1-3 s (it imports its
    plotting module, and matplotlib with it), which an EXR's read or write never needs."""
    import colour

    return colour


# --------------------------------------------------------------------------------------
# sRGB transfer function
# --------------------------------------------------------------------------------------


def srgb_encode(linear) -> np.ndarray:
    """Linear values -> sRGB-encoded values (IEC 61966-2-1 inverse EOTF), via colour-science.

    ``12.92 x`` for ``x <= 0.0031308``, ``1.055 x**(1/2.4) - 0.055`` above.  No clipping.
    """
    colour = _colour()
    with colour.domain_range_scale("reference"):
        return np.asarray(colour.cctf_encoding(np.asarray(linear, dtype=np.float64), function="sRGB"))


def _srgb_oiio(linear) -> np.ndarray:
    """sRGB-encoded values of linear ``linear`` (any shape, float), by OpenImageIO's
    colour management: float32, within 1e-5 of `srgb_encode` (see the module's text)."""
    a = np.ascontiguousarray(np.asarray(linear, np.float32))
    flat = a.reshape(1, -1, 1)
    out = oiio.ImageBufAlgo.colorconvert(oiio.ImageBuf(flat), "linear", "sRGB")
    if out.has_error:  # pragma: no cover - an OpenImageIO without its built-in sRGB
        raise ImageError(f"OpenImageIO could not encode sRGB: {out.geterror()}")
    return out.get_pixels(oiio.FLOAT).reshape(a.shape)


def srgb_decode(encoded) -> np.ndarray:
    """sRGB-encoded values -> linear values (IEC 61966-2-1 EOTF), via colour-science."""
    colour = _colour()
    with colour.domain_range_scale("reference"):
        return np.asarray(colour.cctf_decoding(np.asarray(encoded, dtype=np.float64), function="sRGB"))


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


def _extension(path: str, supported: tuple[str, ...], what: str) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in supported:
        raise ImageError(
            f"{path}: cannot {what} images with extension {ext or '(none)'!r}; "
            f"supported extensions are {', '.join(supported)}"
        )
    return ext


def _oiio_error(obj=None) -> str:
    msg = ""
    if obj is not None:
        try:
            msg = obj.geterror()
        except Exception:  # pragma: no cover - defensive
            msg = ""
    if not msg:
        msg = oiio.geterror()
    return msg.strip() or "unknown OpenImageIO error"


def _check_pixels(path: str, arr, what: str) -> np.ndarray:
    """Return ``arr`` as a numpy float array, or raise ImageError."""
    try:
        a = np.asarray(arr)
    except Exception as exc:
        raise ImageError(f"{path}: {what} is not convertible to an array ({exc})") from exc
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ImageError(f"{path}: {what} must be a real-valued numeric array, got dtype {a.dtype}")
    return a


def _check_finite(path: str, a: np.ndarray, what: str) -> None:
    finite = np.isfinite(a)
    if not finite.all():
        bad = np.argwhere(~finite.reshape(a.shape[0], a.shape[1], -1).all(axis=-1))
        n_nan = int(np.isnan(a).sum())
        n_inf = int(np.isinf(a).sum())
        y, x = (int(v) for v in bad[0])
        raise ImageError(
            f"{path}: {what} must be finite, found {n_nan} NaN and {n_inf} Inf values "
            f"in {len(bad)} pixel(s) (first at row {y}, column {x}); refusing to write a broken image"
        )


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _write_oiio(tmp: str, spec: oiio.ImageSpec, pixels: np.ndarray) -> None:
    """Write ``pixels`` described by ``spec`` to ``tmp`` with OIIO's ImageOutput."""
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise ImageError(f"{tmp}: OpenImageIO cannot create a writer: {_oiio_error()}")
    try:
        if not out.open(tmp, spec):
            raise ImageError(f"{tmp}: OpenImageIO could not open the file for writing: {_oiio_error(out)}")
        if not out.write_image(pixels):
            raise ImageError(f"{tmp}: OpenImageIO failed writing the pixels: {_oiio_error(out)}")
    finally:
        ok = out.close()
    if not ok:
        raise ImageError(f"{tmp}: OpenImageIO failed closing the file: {_oiio_error(out)}")


def _atomic_write(path: str, spec: oiio.ImageSpec, pixels: np.ndarray) -> None:
    """Write to a temp file next to ``path`` (same extension), then os.replace it on ``path``."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise ImageError(f"{path}: cannot write image, directory {directory} does not exist")
    base, ext = os.path.splitext(os.path.basename(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{base}.tmp-", suffix=ext, dir=directory)
    except OSError as exc:
        raise ImageError(
            f"{path}: cannot write image, directory {directory} is not writable ({exc.strerror or exc})"
        ) from exc
    os.close(fd)
    try:
        _write_oiio(tmp, spec, pixels)
        # mkstemp creates the file 0600; give the image the usual permissions.
        os.chmod(tmp, 0o666 & ~_current_umask())
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise ImageError(f"{path}: cannot move the written image into place ({exc.strerror or exc})") from exc
    except ImageError as exc:
        _remove_quietly(tmp)
        msg = str(exc)
        if not msg.startswith(path):
            msg = f"{path}: {msg}"
        raise ImageError(msg) from exc
    except BaseException:
        # Any other failure, including KeyboardInterrupt: leave no temp file behind.
        _remove_quietly(tmp)
        raise


def check_writable(path, *, exts: tuple[str, ...] = (".exr", ".png", ".jpg", ".jpeg")) -> None:
    """Raise ImageError now if ``path`` could not be written later (bad extension, missing
    or read-only directory), so a long render does not end in a failed write."""
    path = os.fspath(path)
    _extension(path, exts, "write")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise ImageError(f"{path}: cannot write image, directory {directory} does not exist")
    if os.path.isdir(path):
        raise ImageError(f"{path}: is a directory, expected an image file name")
    if not os.access(directory, os.W_OK):
        raise ImageError(f"{path}: cannot write image, directory {directory} is not writable")


def _remove_quietly(p: str) -> None:
    try:
        os.remove(p)
    except FileNotFoundError:
        pass
    except OSError:  # pragma: no cover - nothing more we can do
        pass


# --------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------


_ENCODE_ROWS = 256


def write_image(path, rgb, *, exposure: float = 0.0, attributes: Mapping[str, str] | None = None,
                encoded: bool = False) -> None:
    """Write linear Rec.709 radiance ``rgb`` of shape (H, W, 3) to ``path``.

    The format follows the extension (case-insensitive):

    * ``.exr``: float32 linear, values scaled by ``2**exposure``;
    * ``.png`` / ``.jpg`` / ``.jpeg``: 8-bit sRGB; values are scaled by ``2**exposure``,
      clipped to [0, 1], sRGB-encoded with OpenImageIO (within 1e-5 of `srgb_encode`, see
      the module's text) and rounded to uint8. With ``encoded=True`` the values are
      display values already (a debugging view, a colour map): clipped to [0, 1] and
      rounded to uint8 as they are, without the sRGB encoding (not for ``.exr``).

    Raises :class:`ImageError` for an unknown extension, a wrong shape, NaN/Inf pixels,
    a missing or non-writable directory, or any OpenImageIO failure.  The write is
    atomic (temp file + :func:`os.replace`).  ``attributes`` are recorded in the file as
    string metadata (OpenImageIO attributes, e.g. PNG text chunks).
    """
    path = os.fspath(path)
    ext = _extension(path, _WRITE_EXTENSIONS, "write")
    a = _check_pixels(path, rgb, "image")
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ImageError(f"{path}: expected an (H, W, 3) linear RGB image, got an array of shape {a.shape}")
    if not np.isfinite(exposure):
        raise ImageError(f"{path}: exposure must be finite, got {exposure!r}")
    _check_finite(path, a, "image")
    if encoded and ext == ".exr":
        raise ImageError(f"{path}: encoded=True writes display values to an 8-bit file; an EXR holds linear values")
    scale = 2.0 ** float(exposure)
    h, w = a.shape[:2]

    if ext == ".exr":
        # float32 throughout (a 4096x4096 image is 192 MB; no float64 copy)
        with np.errstate(over="ignore"):  # overflow is reported just below
            pixels = np.asarray(a, np.float32) * np.float32(scale)
        _check_finite(path, pixels, f"image times 2**exposure (exposure {exposure})")
        spec = oiio.ImageSpec(w, h, 3, "float")
        spec.channelnames = ("R", "G", "B")
        spec.attribute("compression", "zip")
    else:
        # encoded in blocks of rows, so the float sRGB transform never holds the whole image
        pixels = np.empty((h, w, 3), np.uint8)
        for y0 in range(0, h, _ENCODE_ROWS):
            block = np.clip(np.asarray(a[y0:y0 + _ENCODE_ROWS], np.float64) * scale, 0.0, 1.0)
            shown = block if encoded else _srgb_oiio(block)
            pixels[y0:y0 + _ENCODE_ROWS] = np.clip(np.round(shown * 255.0), 0, 255).astype(np.uint8)
        spec = oiio.ImageSpec(w, h, 3, "uint8")
        spec.channelnames = ("R", "G", "B")
        spec.attribute("oiio:ColorSpace", "sRGB")
        if ext in (".jpg", ".jpeg"):
            spec.attribute("Compression", f"jpeg:{_JPEG_QUALITY}")
    for name, value in (attributes or {}).items():
        spec.attribute(str(name), str(value))
    _atomic_write(path, spec, np.ascontiguousarray(pixels))


def write_exr_layers(path, layers: Mapping[str, np.ndarray]) -> None:
    """Write several named float32 layers into one multi-channel EXR.

    An (H, W, 3) layer ``NAME`` becomes channels ``NAME.R``, ``NAME.G``, ``NAME.B``; an
    (H, W) or (H, W, 1) layer becomes ``NAME.Y``.  A layer called ``"beauty"`` is written
    as plain ``R``, ``G``, ``B`` (or ``Y``).  All layers must share (H, W) and be finite.
    The write is atomic.  :func:`read_exr_layers` inverts it ((H, W, 1) comes back as
    (H, W)).
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext != ".exr":
        raise ImageError(f"{path}: multi-layer images must be written as .exr, got extension {ext or '(none)'!r}")
    if not isinstance(layers, Mapping) or not layers:
        raise ImageError(f"{path}: expected a non-empty dict of layer name -> array")
    names: list[str] = []
    planes: list[np.ndarray] = []
    hw = None
    for name, arr in layers.items():
        if not isinstance(name, str) or not name or name.startswith(".") or name.endswith("."):
            raise ImageError(f"{path}: layer names must be non-empty strings not starting/ending with '.', got {name!r}")
        a = _check_pixels(path, arr, f"layer {name!r}")
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.ndim == 2:
            suffixes = ("Y",)
            a = a[..., None]
        elif a.ndim == 3 and a.shape[2] == 3:
            suffixes = ("R", "G", "B")
        else:
            raise ImageError(f"{path}: layer {name!r} must have shape (H, W), (H, W, 1) or (H, W, 3), got {np.shape(arr)}")
        if hw is None:
            hw = a.shape[:2]
            if 0 in hw:
                raise ImageError(f"{path}: layer {name!r} is empty, shape {np.shape(arr)}")
        elif a.shape[:2] != hw:
            raise ImageError(
                f"{path}: all layers must have the same height and width; layer {name!r} is "
                f"{a.shape[:2]} but the first layer is {hw}"
            )
        with np.errstate(over="ignore"):  # overflow is reported just below
            a32 = a.astype(np.float32)
        _check_finite(path, a32, f"layer {name!r}")
        prefix = "" if name == "beauty" else f"{name}."
        names.extend(prefix + s for s in suffixes)
        planes.append(a32)
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ImageError(f"{path}: layer names give duplicate channel names {dup}")
    pixels = np.ascontiguousarray(np.concatenate(planes, axis=2))
    h, w = hw
    spec = oiio.ImageSpec(w, h, len(names), "float")
    spec.channelnames = tuple(names)
    spec.attribute("compression", "zip")
    _atomic_write(path, spec, pixels)


# --------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------


def _open_for_reading(path: str, exts: tuple[str, ...]):
    if not os.path.exists(path):
        raise ImageError(f"{path}: no such file (expected an image with extension {', '.join(exts)})")
    if os.path.isdir(path):
        raise ImageError(f"{path}: is a directory, expected an image file")
    config = oiio.ImageSpec()
    # Keep straight (unassociated) colour for PNGs with alpha; we drop alpha anyway.
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(path, config)
    if inp is None:
        raise ImageError(f"{path}: cannot read image: {_oiio_error()}")
    return inp


def _read_all(path: str, inp, fmt) -> np.ndarray:
    try:
        spec = inp.spec()
        data = inp.read_image(fmt)
        if data is None:
            raise ImageError(f"{path}: cannot read the pixels: {_oiio_error(inp)}")
    finally:
        inp.close()
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[..., None]
    if data.ndim != 3 or data.shape[:2] != (spec.height, spec.width):
        raise ImageError(
            f"{path}: expected a 2-D image of {spec.width}x{spec.height} pixels, "
            f"got pixel data of shape {data.shape} (volumetric/deep images are not supported)"
        )
    return data


def read_image(path) -> np.ndarray:
    """Read an image as LINEAR float32 RGB of shape (H, W, 3).

    EXR/HDR values are returned as stored; PNG/JPEG integers are scaled to [0, 1] and
    decoded from sRGB.  Alpha is dropped; a 1-channel (or grey + alpha) image is repeated
    to three channels; for EXRs with named layers the plain ``R``, ``G``, ``B`` channels
    are used.  Raises :class:`ImageError` for a missing or unreadable file, an
    unsupported extension or channel count.
    """
    path = os.fspath(path)
    ext = _extension(path, _READ_EXTENSIONS, "read")
    inp = _open_for_reading(path, _READ_EXTENSIONS)
    spec = inp.spec()
    names = list(spec.channelnames)
    native = spec.format
    if ext in _LDR_EXTENSIONS:
        basetype = native.basetype
        if basetype == oiio.UINT8:
            fmt, scale = "uint8", 255.0
        elif basetype == oiio.UINT16:
            fmt, scale = "uint16", 65535.0
        else:
            fmt, scale = "float", None
    else:
        fmt, scale = "float", None
    data = _read_all(path, inp, fmt)
    nch = data.shape[2]

    if all(c in names for c in ("R", "G", "B")):
        rgb = data[..., [names.index("R"), names.index("G"), names.index("B")]]
    elif nch == 1 or (nch == 2 and spec.alpha_channel == 1):
        rgb = np.repeat(data[..., :1], 3, axis=2)
    elif nch == 3 or (nch == 4 and spec.alpha_channel in (-1, 3)):
        rgb = data[..., :3]
    else:
        raise ImageError(
            f"{path}: expected 1 (grey), 2 (grey + alpha), 3 (RGB) or 4 (RGBA) channels, "
            f"found {nch} channels {names}"
        )

    if ext in _LDR_EXTENSIONS:
        x = rgb.astype(np.float64)
        if scale is not None:
            x = x / scale
        rgb = srgb_decode(x)
    return np.ascontiguousarray(rgb, dtype=np.float32)


def read_exr_layers(path) -> dict[str, np.ndarray]:
    """Read an EXR written by :func:`write_exr_layers` back into ``{name: array}``.

    Channels ``NAME.R/G/B`` -> (H, W, 3), ``NAME.Y`` -> (H, W), ``NAME.R/G/B/A`` ->
    (H, W, 4); plain channels (no ``.``) form the layer ``"beauty"``.  All float32.
    Any other channel grouping raises :class:`ImageError`.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext != ".exr":
        raise ImageError(f"{path}: expected a multi-layer .exr file, got extension {ext or '(none)'!r}")
    inp = _open_for_reading(path, (".exr",))
    names = list(inp.spec().channelnames)
    data = _read_all(path, inp, "float")

    groups: dict[str, dict[str, int]] = {}
    for i, cname in enumerate(names):
        prefix, dot, suffix = cname.rpartition(".")
        layer = prefix if dot else "beauty"
        if layer in groups and suffix in groups[layer]:
            raise ImageError(f"{path}: duplicate channel {cname!r}")
        groups.setdefault(layer, {})[suffix] = i

    result: dict[str, np.ndarray] = {}
    for layer, chans in groups.items():
        keys = set(chans)
        if keys == {"R", "G", "B"}:
            order = ["R", "G", "B"]
        elif keys == {"R", "G", "B", "A"}:
            order = ["R", "G", "B", "A"]
        elif keys == {"Y"}:
            order = ["Y"]
        else:
            raise ImageError(
                f"{path}: layer {layer!r} has channels {sorted(keys)}; expected R,G,B (colour), "
                f"R,G,B,A or Y (scalar)"
            )
        arr = data[..., [chans[k] for k in order]].astype(np.float32)
        if order == ["Y"]:
            arr = arr[..., 0]
        result[layer] = np.ascontiguousarray(arr)
    return result
