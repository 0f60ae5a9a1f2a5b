"""Target and mask images for a fit, checked against the scene camera (numpy, outside jit).

A target is linear RGB radiance: an EXR/HDR as stored, or a PNG/JPEG decoded from sRGB
(`render._image_io.read_image`, colour-science's sRGB EOTF). A mask is any image of the
same size; a pixel is used where any channel is non-zero.
"""

from __future__ import annotations

import os

import numpy as np
import OpenImageIO as oiio

from render._image_io import read_image

from ._errors import FitError


def _channel_names(path: str) -> list[str] | None:
    """The channel names of an image file, or None if OpenImageIO cannot open it (then
    `read_image` raises its own ImageError naming the file)."""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        oiio.geterror()
        return None
    try:
        return list(inp.spec().channelnames)
    finally:
        inp.close()


def check_target(img, width: int, height: int, *, name: str = "target") -> np.ndarray:
    """Check a target image for a camera of `width` x `height` pixels and return it as
    float32 (H, W, 3). Raises `FitError` naming `name` for a wrong shape, NaN or infinite
    pixels, negative values or an all-black image."""
    a = np.asarray(img)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise FitError(f"{name}: expected a real-valued image, got an array of dtype {a.dtype}")
    if a.ndim != 3 or a.shape[2] != 3:
        raise FitError(f"{name}: expected an RGB image of shape (H, W, 3), got an array of shape {a.shape}")
    h, w = a.shape[:2]
    if (w, h) != (width, height):
        raise FitError(f"{name}: the image is {w}x{h} pixels but the scene camera renders {width}x{height} "
                       f"(width x height); resize the image or set [camera] width/height to match")
    a = a.astype(np.float32)
    bad = ~np.isfinite(a)
    if bad.any():
        ys, xs = np.nonzero(bad.any(axis=2))
        raise FitError(f"{name}: {int(bad.sum())} NaN or infinite values in {len(ys)} pixels "
                       f"(first at x={xs[0]}, y={ys[0]}); a target must be finite linear radiance")
    if (a < 0).any():
        raise FitError(f"{name}: {int((a < 0).sum())} negative values (minimum {float(a.min()):.4g}); "
                       f"a target must be non-negative linear radiance")
    if not a.max() > 0:
        raise FitError(f"{name}: the image is all black; a fit needs a lit target")
    return a


def read_target(path, width: int, height: int) -> np.ndarray:
    """Read a target image (EXR linear; PNG/JPEG decoded from sRGB) and check it against a
    camera of `width` x `height` pixels. Returns float32 (H, W, 3) linear RGB.

    Raises `FitError` for grey (1- or 2-channel) images, a wrong size (stating both
    sizes), NaN/infinite or negative pixels, an all-black image; `render.ImageError` for a
    missing or unreadable file. Both name the file.
    """
    path = os.fspath(path)
    names = _channel_names(path) if os.path.isfile(path) else None
    if names is not None and not all(c in names for c in ("R", "G", "B")):
        if len(names) in (1, 2):
            raise FitError(f"{path}: the image has {len(names)} channel(s) {names} (grey); a fit needs an "
                           f"RGB target (3 channels, or 4 with alpha)")
        if len(names) > 4:
            raise FitError(f"{path}: the image has {len(names)} channels {names} and none named R, G, B; "
                           f"a fit needs an RGB target (3 channels, or 4 with alpha)")
    return check_target(read_image(path), width, height, name=path)


def check_mask(mask, width: int, height: int, *, name: str = "mask") -> np.ndarray:
    """A mask as bool (H, W): an (H, W) or (H, W, C) array, non-zero (in any channel) = use
    the pixel. Raises `FitError` for a wrong size, non-finite values or an empty mask."""
    m = np.asarray(mask)
    if m.ndim == 3:
        if not np.all(np.isfinite(m)):
            raise FitError(f"{name}: the mask has NaN or infinite values")
        m = np.any(m != 0, axis=2)
    elif m.ndim == 2:
        if m.dtype != bool and not np.all(np.isfinite(m)):
            raise FitError(f"{name}: the mask has NaN or infinite values")
        m = m != 0
    else:
        raise FitError(f"{name}: expected a mask of shape (H, W) or (H, W, C), got an array of shape {m.shape}")
    h, w = m.shape
    if (w, h) != (width, height):
        raise FitError(f"{name}: the mask is {w}x{h} pixels but the scene camera renders {width}x{height} "
                       f"(width x height)")
    if not m.any():
        raise FitError(f"{name}: the mask selects no pixel (every pixel is zero)")
    return m


def read_mask(path, width: int, height: int) -> np.ndarray:
    """Read a mask image (any format `read_image` reads); non-zero = use the pixel."""
    path = os.fspath(path)
    return check_mask(read_image(path), width, height, name=path)
