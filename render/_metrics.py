"""Image comparison metrics (numpy, outside jit).

The project's reference comparisons use the *relative RMSE of KxK-pooled images*:
both images are averaged over KxK pixel blocks (:func:`block_average`), then
``sqrt(mean((a - b)**2)) / mean(ref)``.  Because the references use a box pixel filter,
a KxK block average equals a render at 1/K resolution, and block averaging divides the
per-pixel Monte Carlo noise by about K.

All inputs are linear images of shape (H, W) or (H, W, C); means are taken over every
pixel and channel.  Computations are in float64.
"""

from __future__ import annotations

import numpy as np

from ._image_io import _colour

__all__ = ["block_average", "delta_e_2000", "linear_srgb_to_lab", "relative_mean_error", "relative_rmse"]


def _as_image(x, name: str) -> np.ndarray:
    a = np.asarray(x)
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == bool:
        raise ValueError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    if a.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (H, W) or (H, W, C), got {a.shape}")
    return a


def block_average(img, k: int) -> np.ndarray:
    """Mean over non-overlapping k x k pixel blocks: (H, W, C) -> (H//k, W//k, C).

    (H, W) input gives (H//k, W//k).  If k does not divide H or W the remainder rows at
    the bottom and columns at the right are CROPPED (dropped) before averaging, so every
    output pixel is the mean of exactly k*k input pixels.  The result has the input's
    float dtype (float64 for integer input); sums are accumulated in float64.
    ``k == 1`` returns a float copy.
    """
    a = _as_image(img, "img")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"block size k must be a positive integer, got {k!r}")
    k = int(k)
    h, w = a.shape[:2]
    if k > h or k > w:
        raise ValueError(f"block size {k} is larger than the image ({h}x{w} pixels, shape {a.shape})")
    out_dtype = np.result_type(a.dtype, np.float32) if np.issubdtype(a.dtype, np.floating) else np.float64
    hh, ww = h // k, w // k
    crop = a[: hh * k, : ww * k].astype(np.float64)
    blocks = crop.reshape(hh, k, ww, k, *a.shape[2:])
    return blocks.mean(axis=(1, 3)).astype(out_dtype)


def _pair(img, ref, block: int) -> tuple[np.ndarray, np.ndarray]:
    a = _as_image(img, "img")
    b = _as_image(ref, "ref")
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: img has shape {a.shape}, ref has shape {b.shape}")
    for name, x in (("img", a), ("ref", b)):
        if not np.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or Inf values")
    if block != 1:
        a = block_average(a, block)
        b = block_average(b, block)
    return a.astype(np.float64), b.astype(np.float64)


def _ref_mean(b: np.ndarray) -> float:
    m = float(b.mean())
    if not m > 0.0:
        raise ValueError(f"the reference mean must be positive to normalise by it, got {m}")
    return m


def relative_rmse(img, ref, *, block: int = 1) -> float:
    """``sqrt(mean((a - b)**2)) / mean(b)`` where a, b are ``img``, ``ref`` after
    ``block x block`` averaging (:func:`block_average`; remainder cropped).

    Shapes must match (ValueError naming both); ``mean(ref)`` must be positive.
    """
    a, b = _pair(img, ref, block)
    return float(np.sqrt(np.mean((a - b) ** 2)) / _ref_mean(b))


def relative_mean_error(img, ref, *, block: int = 1) -> float:
    """Signed relative bias ``(mean(a) - mean(b)) / mean(b)`` after optional block
    averaging (cropping the remainder changes which pixels enter the means)."""
    a, b = _pair(img, ref, block)
    mb = _ref_mean(b)
    return float((a.mean() - mb) / mb)


def linear_srgb_to_lab(rgb) -> np.ndarray:
    """Linear sRGB (Rec.709 primaries, D65) -> CIE L*a*b* (D65), via colour-science.

    RGB (1, 1, 1) is the reference white: it maps to exactly (100, 0, 0).  (The white
    point used is the chromaticity of the colourspace matrix applied to (1, 1, 1), which
    differs from the rounded D65 (0.3127, 0.3290) by ~1e-5.)
    """
    a = np.asarray(rgb, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected RGB data with a last axis of size 3, got shape {a.shape}")
    colour = _colour()
    with colour.domain_range_scale("reference"):
        cs = colour.RGB_COLOURSPACES["sRGB"]
        xyz = colour.RGB_to_XYZ(a, cs, apply_cctf_decoding=False)
        white = colour.XYZ_to_xy(colour.RGB_to_XYZ(np.ones(3), cs, apply_cctf_decoding=False))
        return np.asarray(colour.XYZ_to_Lab(xyz, white))


def delta_e_2000(img, ref) -> float:
    """Mean CIEDE2000 colour difference between two LINEAR sRGB images (H, W, 3).

    Each pixel goes linear sRGB -> XYZ -> L*a*b* (D65 white, RGB (1,1,1) = white) with
    colour-science, then ``colour.delta_E(..., method="CIE 2000")``; the mean over pixels
    is returned.  Values are used as given (no exposure or clipping), so scale the
    images to the intended display white first.  ~1 is a just-noticeable difference.
    """
    a, b = _pair(img, ref, 1)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"delta_e_2000 needs (H, W, 3) RGB images, got shape {a.shape}")
    colour = _colour()
    with colour.domain_range_scale("reference"):
        de = colour.delta_E(linear_srgb_to_lab(a), linear_srgb_to_lab(b), method="CIE 2000")
    return float(np.mean(de))
