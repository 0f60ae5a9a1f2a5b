"""Tests for render._metrics and for the reference images in tests/data."""

from __future__ import annotations

import os
import re
from pathlib import Path

import colour
import numpy as np
import pytest

from render._image_io import read_image
from render._metrics import (
    block_average,
    delta_e_2000,
    linear_srgb_to_lab,
    relative_mean_error,
    relative_rmse,
)

DATA = Path(__file__).parent / "data"


# ----------------------------------------------------------------------------- block_average


def test_block_average_known_values():
    img = np.arange(4 * 6 * 2, dtype=np.float64).reshape(4, 6, 2)
    out = block_average(img, 2)
    assert out.shape == (2, 3, 2)
    # Block (0, 0), channel 0: pixels (0,0),(0,1),(1,0),(1,1) hold 0, 2, 12, 14.
    assert out[0, 0, 0] == pytest.approx((0 + 2 + 12 + 14) / 4)
    assert out[0, 0, 1] == pytest.approx((1 + 3 + 13 + 15) / 4)
    # Block (1, 2), channel 1: pixels (2,4),(2,5),(3,4),(3,5) -> 2*(6*r+c)+1.
    expected = np.mean([2 * (6 * r + c) + 1 for r in (2, 3) for c in (4, 5)])
    assert out[1, 2, 1] == pytest.approx(expected)
    # Whole-image block average of a 2x2-divisible image keeps the mean.
    assert out.mean() == pytest.approx(img.mean())


def test_block_average_crops_remainder():
    img = np.zeros((5, 7, 1))
    img[:4, :6] = 1.0
    img[4, :] = 100.0  # the cropped bottom row
    img[:, 6] = 100.0  # the cropped right column
    out = block_average(img, 2)
    assert out.shape == (2, 3, 1)
    np.testing.assert_array_equal(out, np.ones((2, 3, 1)))


def test_block_average_2d_k1_and_dtype():
    img = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = block_average(img, 1)
    assert out.dtype == np.float32 and out.shape == (3, 4)
    np.testing.assert_array_equal(out, img)
    assert block_average(img, 3).tolist() == [[np.mean(img[:, :3])]]
    assert block_average(np.ones((2, 2, 3), dtype=np.int32), 2).dtype == np.float64


@pytest.mark.parametrize("k", [0, -1, 2.0, True])
def test_block_average_rejects_bad_k(k):
    with pytest.raises(ValueError, match="block size"):
        block_average(np.zeros((4, 4, 3)), k)


def test_block_average_rejects_block_larger_than_image():
    with pytest.raises(ValueError, match=r"larger than the image"):
        block_average(np.zeros((4, 8, 3)), 5)


# ----------------------------------------------------------------------------- errors / bias


def test_relative_rmse_zero_for_identical():
    ref = np.random.default_rng(0).random((8, 8, 3)) + 0.1
    assert relative_rmse(ref, ref) == 0.0
    assert relative_rmse(ref.copy(), ref, block=4) == 0.0


def test_relative_rmse_constant_offset_hand_value():
    ref = np.full((4, 6, 3), 2.0)
    assert relative_rmse(ref + 0.5, ref) == pytest.approx(0.25)
    assert relative_rmse(ref - 0.5, ref, block=2) == pytest.approx(0.25)
    # Random reference: RMSE of a constant offset c is c; divided by the reference mean.
    r = np.random.default_rng(1).random((8, 8, 3)) + 0.5
    assert relative_rmse(r + 0.1, r) == pytest.approx(0.1 / r.mean())
    assert relative_rmse(r + 0.1, r, block=4) == pytest.approx(0.1 / r.mean())


def test_relative_rmse_block_averaging_removes_checkerboard():
    ref = np.ones((8, 8, 1))
    noise = np.indices((8, 8)).sum(axis=0)[..., None] % 2 * 2.0 - 1.0  # +-1 checkerboard
    img = ref + 0.1 * noise
    assert relative_rmse(img, ref) == pytest.approx(0.1)
    assert relative_rmse(img, ref, block=2) == pytest.approx(0.0, abs=1e-15)


def test_shape_mismatch_names_both_shapes():
    with pytest.raises(ValueError, match=r"\(4, 4, 3\).*\(4, 5, 3\)"):
        relative_rmse(np.ones((4, 4, 3)), np.ones((4, 5, 3)))
    with pytest.raises(ValueError, match=r"\(2, 2\).*\(2, 2, 3\)"):
        relative_mean_error(np.ones((2, 2)), np.ones((2, 2, 3)))


def test_nonpositive_reference_mean_raises():
    with pytest.raises(ValueError, match="reference mean"):
        relative_rmse(np.ones((2, 2)), np.zeros((2, 2)))


def test_nonfinite_input_raises():
    a = np.ones((2, 2, 3))
    b = a.copy()
    b[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        relative_rmse(a, b)


def test_relative_mean_error_signed():
    ref = np.random.default_rng(2).random((6, 6, 3)) + 0.2
    assert relative_mean_error(1.1 * ref, ref) == pytest.approx(0.1)
    assert relative_mean_error(0.75 * ref, ref, block=3) == pytest.approx(-0.25)
    assert relative_mean_error(ref, ref) == 0.0


# ----------------------------------------------------------------------------- CIEDE2000


def test_delta_e_zero_for_identical():
    img = np.random.default_rng(3).random((5, 5, 3))
    assert delta_e_2000(img, img) == pytest.approx(0.0, abs=1e-12)


def test_white_maps_to_lab_100():
    np.testing.assert_allclose(linear_srgb_to_lab(np.ones(3)), [100.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(linear_srgb_to_lab(np.zeros(3)), [0.0, 0.0, 0.0], atol=1e-9)


def test_delta_e_pure_lightness_difference_hand_value():
    # L* = 50 is Y = (66/116)**3; grey vs white differ only in lightness:
    # dE00 = dL / S_L with S_L = 1 + 0.015 (Lbar-50)^2 / sqrt(20 + (Lbar-50)^2), Lbar = 75.
    y50 = (66.0 / 116.0) ** 3
    s_l = 1.0 + 0.015 * 25.0**2 / np.sqrt(20.0 + 25.0**2)
    img = np.full((3, 4, 3), y50)
    ref = np.ones((3, 4, 3))
    assert delta_e_2000(img, ref) == pytest.approx(50.0 / s_l, rel=1e-3)


def test_delta_e_is_mean_over_pixels_and_matches_colour():
    rng = np.random.default_rng(4)
    a = rng.random((4, 4, 3))
    b = rng.random((4, 4, 3))
    per_pixel = colour.delta_E(linear_srgb_to_lab(a), linear_srgb_to_lab(b), method="CIE 2000")
    assert per_pixel.shape == (4, 4)
    assert delta_e_2000(a, b) == pytest.approx(float(per_pixel.mean()))
    # A saturated red vs its slightly darker self: small but nonzero.
    red = np.zeros((1, 1, 3))
    red[..., 0] = 0.5
    assert 0.1 < delta_e_2000(red * 0.98, red) < 2.0


# ----------------------------------------------------------------------------- tests/data

EXPECTED = {
    # file: (shape (H, W, 3), noise file)
    "glass_sphere_whitted_x4.exr": ((48, 64, 3), "glass_sphere_whitted.noise.txt"),
    "glass_sphere_whitted_x8.exr": ((24, 32, 3), "glass_sphere_whitted.noise.txt"),
    "milk_sphere_volpath_x8.exr": ((24, 24, 3), "milk_sphere_volpath.noise.txt"),
    "skim_vs_whole_volpath_x8.exr": ((20, 32, 3), "skim_vs_whole_volpath.noise.txt"),
    "marble_scales_volpath_x8.exr": ((16, 36, 3), "marble_scales_volpath.noise.txt"),
    "milk_in_glass_sphere_volpath_x8.exr": ((24, 24, 3), "milk_in_glass_sphere_volpath.noise.txt"),
    "glass_of_milk_volpath_half_x4.exr": ((40, 30, 3), "glass_of_milk_volpath_half.noise.txt"),
}


def _noise_notes(name):
    text = (DATA / name).read_text()
    res = re.search(r"^resolution (\d+)x(\d+)", text, re.M)
    mean = re.search(r"^image_mean ([0-9.eE+-]+)", text, re.M)
    blocks = {
        int(k): float(rel)
        for k, rel in re.findall(r"^noise block(\d+)x\1: rmse \S+ relative_to_mean ([0-9.]+)%", text, re.M)
    }
    return {
        "resolution": (int(res.group(1)), int(res.group(2))),  # W x H
        "image_mean": float(mean.group(1)) if mean else None,
        "noise": blocks,
    }


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_reference_loads_with_expected_shape(name):
    shape, _ = EXPECTED[name]
    img = read_image(DATA / name)
    assert img.dtype == np.float32
    assert img.shape == shape
    assert np.isfinite(img).all()
    assert img.min() >= 0.0 and img.max() > 0.0


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_reference_matches_its_notes(name):
    shape, notes_name = EXPECTED[name]
    notes = _noise_notes(notes_name)
    assert set(notes["noise"]) == {1, 2, 4, 8}
    # The file is an exact k x k reduction of the rendered resolution.
    w, h = notes["resolution"]
    k = int(re.search(r"_x(\d+)\.exr$", name).group(1))
    assert (h // k, w // k) == shape[:2] and h % k == 0 and w % k == 0
    img = read_image(DATA / name)
    mean = notes["image_mean"]
    if mean is None:
        # Merged render without an image_mean line: the full render's mean, 0.34408477,
        # measured when the file was reduced (see tests/data/README.md).
        assert name.startswith("milk_sphere")
        mean = 0.34408477
    assert float(img.mean(dtype=np.float64)) == pytest.approx(mean, rel=0.01)


def test_whitted_x4_pools_to_the_provided_x8():
    x4 = read_image(DATA / "glass_sphere_whitted_x4.exr")
    x8 = read_image(DATA / "glass_sphere_whitted_x8.exr")
    np.testing.assert_allclose(block_average(x4, 2), x8, rtol=1e-5, atol=1e-8)
    # The x8 file is the x4 one pooled: their metrics at the coarse scale agree with a
    # direct numpy evaluation of sqrt(mean((a - b)^2)) / mean(b) on a real image pair.
    a, b = block_average(x4, 2).astype(np.float64), x8.astype(np.float64)
    assert relative_rmse(block_average(x4, 2), x8) < 1e-6
    scaled = 1.1 * x8
    want = np.sqrt(np.mean((scaled - b) ** 2)) / b.mean()
    assert want == pytest.approx(0.1 * np.sqrt(np.mean(b**2)) / b.mean())
    assert relative_rmse(scaled, x8) == pytest.approx(want, rel=1e-6)
    assert relative_rmse(x4, 1.1 * x8.repeat(2, 0).repeat(2, 1), block=2) == pytest.approx(
        np.sqrt(np.mean((a - 1.1 * b) ** 2)) / (1.1 * b.mean()), rel=1e-5)


def test_data_folder_is_small_and_documented():
    files = [p for p in DATA.iterdir() if p.is_file()]
    total = sum(p.stat().st_size for p in files)
    assert total < 200_000, f"tests/data holds {total} bytes"
    readme = (DATA / "README.md").read_text()
    for p in files:
        if p.name != "README.md":
            assert p.name in readme or p.suffix == ".txt", f"{p.name} not described in README.md"
    assert os.path.getsize(DATA / "glass_sphere_whitted_x4.exr") < 64_000
