"""Tests for render._image_io: formats, sRGB, errors and atomic writes."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import OpenImageIO as oiio
import pytest

from render._image_io import (
    ImageError,
    read_exr_layers,
    read_image,
    srgb_decode,
    srgb_encode,
    write_exr_layers,
    write_image,
)


def _rng(seed=0):
    return np.random.default_rng(seed)


def _oiio_write(path, arr, fmt="float", names=None):
    """Write ``arr`` (H, W, C) directly with OIIO (bypassing the module under test).

    Colour is stored as given (unassociated alpha), not un-premultiplied by OIIO.
    """
    arr = np.ascontiguousarray(arr)
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    if names is not None:
        spec.channelnames = tuple(names)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(arr), out.geterror()
    assert out.close()


def _oiio_read(path, fmt=oiio.UNKNOWN):
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    data = np.asarray(inp.read_image(fmt))
    inp.close()
    return spec, data


def _reference_srgb(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.abs(x) ** (1 / 2.4) - 0.055)


# ----------------------------------------------------------------------------- sRGB


def test_srgb_encode_matches_piecewise_formula():
    x = np.array([0.0, 1e-4, 0.001, 0.003, 0.0031308, 0.0032, 0.01, 0.18, 0.5, 0.9, 1.0])
    np.testing.assert_allclose(srgb_encode(x), _reference_srgb(x), rtol=1e-9, atol=1e-12)
    # Spot values computed by hand.
    np.testing.assert_allclose(srgb_encode(0.001), 0.01292, rtol=1e-12)
    np.testing.assert_allclose(srgb_encode(0.5), 1.055 * 0.5 ** (1 / 2.4) - 0.055, rtol=1e-12)
    np.testing.assert_allclose(srgb_encode(1.0), 1.0, rtol=1e-12)


def test_srgb_decode_inverts_encode():
    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, atol=1e-12)
    np.testing.assert_allclose(srgb_encode(srgb_decode(x)), x, atol=1e-12)
    assert srgb_encode(x).shape == x.shape


# ----------------------------------------------------------------------------- EXR


def test_exr_round_trip_is_exact_float32(tmp_path):
    rgb = (_rng().standard_normal((13, 17, 3)) * 10.0).astype(np.float32)
    rgb[0, 0] = [1e-30, 6.5e4, -3.0]
    p = tmp_path / "img.exr"
    write_image(p, rgb)
    back = read_image(p)
    assert back.dtype == np.float32
    assert back.shape == (13, 17, 3)
    np.testing.assert_array_equal(back, rgb)
    spec, _ = _oiio_read(p)
    assert spec.format == oiio.TypeDesc("float")
    assert list(spec.channelnames) == ["R", "G", "B"]


def test_exr_from_float64_is_rounded_to_float32(tmp_path):
    rgb = _rng(1).random((4, 5, 3))
    p = tmp_path / "img.EXR"  # extension is case-insensitive
    write_image(str(p), rgb)
    np.testing.assert_array_equal(read_image(str(p)), rgb.astype(np.float32))


@pytest.mark.parametrize("exposure,factor", [(1.0, 2.0), (-2.0, 0.25), (0.0, 1.0)])
def test_exposure_scales_exr_values(tmp_path, exposure, factor):
    rgb = _rng(2).random((6, 8, 3)).astype(np.float32)
    p = tmp_path / "e.exr"
    write_image(p, rgb, exposure=exposure)
    np.testing.assert_allclose(read_image(p), rgb * factor, rtol=1e-7)


def test_exposure_overflowing_float32_is_rejected(tmp_path):
    p = tmp_path / "big.exr"
    with pytest.raises(ImageError, match="big.exr"):
        write_image(p, np.full((2, 2, 3), 1e30), exposure=100.0)
    assert not p.exists()


# ----------------------------------------------------------------------------- PNG / JPEG


def test_png_round_trip_within_one_code_value(tmp_path):
    rgb = _rng(3).random((16, 20, 3))
    p = tmp_path / "img.png"
    write_image(p, rgb)
    spec, raw = _oiio_read(p)
    assert spec.format == oiio.TypeDesc("uint8") and spec.nchannels == 3
    # The stored bytes are round(255 * srgb(x)), computed with the plain formula, except
    # where that value lies within 0.003 of a half code (OpenImageIO's encoding is within
    # 1e-5 of the exact one): there one code either way.
    exact = 255 * _reference_srgb(rgb)
    near_half = np.abs(exact - np.floor(exact) - 0.5) < 0.003
    diff = raw.astype(int) - np.round(exact).astype(int)
    assert np.all(diff[~near_half] == 0) and np.all(np.abs(diff) <= 1)
    back = read_image(p)
    assert back.dtype == np.float32 and back.shape == rgb.shape
    # Within half a code value in encoded units (rounding), well within 1/255.
    assert np.abs(srgb_encode(back) - srgb_encode(rgb)).max() <= 0.5 / 255 + 1e-6
    # And in linear units: the sRGB slope is at most 2.3, so under 1.2/255.
    assert np.abs(back - rgb).max() < 1.2 / 255
    # Dark values are much more precise in linear units.
    dark = rgb < 0.05
    assert np.abs(back - rgb)[dark].max() < 0.25 / 255


def test_png_encoding_is_colour_sciences_within_1e5():
    """The write's sRGB encoding (OpenImageIO's) against colour-science's exact one
    (`srgb_encode`) and the plain formula, on a dense ramp of [0, 1] and the toe: within
    1e-5 everywhere, so the 8-bit codes differ only where the exact value is within 0.003
    of a half code (a gamma-2.2 curve, or the toe's slope wrong, is off by far more)."""
    from render._image_io import _srgb_oiio

    x = np.concatenate([np.linspace(0.0, 1.0, 200_001), np.linspace(0.0, 0.01, 20_001)])
    got = _srgb_oiio(x).astype(np.float64)
    exact = srgb_encode(x)
    np.testing.assert_allclose(exact, _reference_srgb(x), rtol=1e-12, atol=1e-15)
    assert np.abs(got - exact).max() < 1e-5
    codes, want = np.round(255 * got), np.round(255 * exact)
    frac = 255 * exact - np.floor(255 * exact)
    assert np.all((codes == want) | (np.abs(frac - 0.5) < 0.003))
    assert np.abs(codes - want).max() <= 1 and (codes != want).mean() < 1e-3


def test_png_clips_and_applies_exposure(tmp_path):
    rgb = np.zeros((2, 3, 3))
    rgb[0, 0] = [0.25, 0.5, 2.0]
    rgb[0, 1] = [-1.0, 0.0, 0.125]
    p = tmp_path / "c.PNG"
    write_image(p, rgb, exposure=2.0)
    _, raw = _oiio_read(p)
    assert raw[0, 0].tolist() == [255, 255, 255]
    assert raw[0, 1].tolist() == [0, 0, round(255 * _reference_srgb(0.5))]
    assert raw[1].max() == 0


@pytest.mark.parametrize("ext", [".jpg", ".jpeg", ".JPG"])
def test_jpeg_is_written_as_srgb(tmp_path, ext):
    # A smooth image survives JPEG compression closely.
    y, x = np.mgrid[0:32, 0:32] / 31.0
    rgb = np.stack([x, y, 0.5 * np.ones_like(x)], axis=-1) ** 2.2
    p = tmp_path / f"smooth{ext}"
    write_image(p, rgb)
    spec, _ = _oiio_read(p)
    assert spec.format == oiio.TypeDesc("uint8")
    back = read_image(p)
    assert back.shape == (32, 32, 3)
    assert np.abs(srgb_encode(back) - srgb_encode(rgb)).mean() < 2.0 / 255


def test_read_16bit_png_decodes_srgb(tmp_path):
    codes = np.array([[[0, 1000, 30000], [40000, 65535, 12345]]], dtype=np.uint16)
    p = tmp_path / "sixteen.png"
    _oiio_write(p, codes, fmt="uint16")
    back = read_image(p)
    np.testing.assert_allclose(back, srgb_decode(codes / 65535.0), rtol=1e-6, atol=1e-9)


def test_read_rgba_png_drops_alpha_without_premultiplying(tmp_path):
    codes = np.array([[[200, 100, 50, 0], [10, 20, 30, 128]]], dtype=np.uint8)
    p = tmp_path / "rgba.png"
    _oiio_write(p, codes, fmt="uint8", names=["R", "G", "B", "A"])
    back = read_image(p)
    assert back.shape == (1, 2, 3)
    np.testing.assert_allclose(back, srgb_decode(codes[..., :3] / 255.0), rtol=1e-6)


# ----------------------------------------------------------------------------- channels


def test_read_one_channel_exr_gives_three_equal_channels(tmp_path):
    grey = _rng(4).random((5, 6, 1)).astype(np.float32)
    p = tmp_path / "grey.exr"
    _oiio_write(p, grey, names=["Y"])
    back = read_image(p)
    assert back.shape == (5, 6, 3)
    for c in range(3):
        np.testing.assert_array_equal(back[..., c], grey[..., 0])


def test_read_rgba_exr_drops_alpha(tmp_path):
    rgba = _rng(5).random((3, 4, 4)).astype(np.float32)
    p = tmp_path / "rgba.exr"
    _oiio_write(p, rgba, names=["R", "G", "B", "A"])
    np.testing.assert_array_equal(read_image(p), rgba[..., :3])


def test_read_unsupported_channel_count_raises(tmp_path):
    data = np.zeros((2, 2, 5), np.float32)
    p = tmp_path / "five.exr"
    _oiio_write(p, data, names=["a", "b", "c", "d", "e"])
    with pytest.raises(ImageError, match=r"five\.exr.*found 5 channels"):
        read_image(p)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("name", ["out.tif", "out.bmp", "out"])
def test_write_unknown_extension_raises(tmp_path, name):
    p = tmp_path / name
    with pytest.raises(ImageError) as err:
        write_image(p, np.zeros((2, 2, 3)))
    msg = str(err.value)
    assert str(p) in msg
    for ext in (".exr", ".png", ".jpg"):
        assert ext in msg
    assert not p.exists()


def test_read_unknown_extension_raises(tmp_path):
    p = tmp_path / "data.txt"
    p.write_text("not an image")
    with pytest.raises(ImageError, match=r"data\.txt.*\.exr"):
        read_image(p)


def test_read_missing_file_raises(tmp_path):
    p = tmp_path / "missing.exr"
    with pytest.raises(ImageError, match="no such file") as err:
        read_image(p)
    assert str(p) in str(err.value)


def test_read_corrupt_file_raises(tmp_path):
    p = tmp_path / "corrupt.exr"
    p.write_bytes(b"this is not an OpenEXR file" * 10)
    with pytest.raises(ImageError) as err:
        read_image(p)
    assert str(p) in str(err.value)


def test_write_missing_directory_raises(tmp_path):
    d = tmp_path / "does" / "not" / "exist"
    with pytest.raises(ImageError, match="does not exist") as err:
        write_image(d / "x.png", np.zeros((2, 2, 3)))
    assert str(d) in str(err.value)


def test_write_parent_is_a_file_raises(tmp_path):
    f = tmp_path / "plainfile"
    f.write_text("x")
    with pytest.raises(ImageError) as err:
        write_image(f / "x.exr", np.zeros((2, 2, 3)))
    assert str(f) in str(err.value)


def test_write_unwritable_directory_raises(tmp_path, monkeypatch):
    # Simulate EACCES when creating the temp file (works even when running as root).
    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    p = tmp_path / "x.exr"
    with pytest.raises(ImageError, match="not writable") as err:
        write_image(p, np.zeros((2, 2, 3)))
    assert str(tmp_path) in str(err.value)
    assert not p.exists()


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores permissions")
def test_write_read_only_directory_raises(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        with pytest.raises(ImageError, match="not writable") as err:
            write_image(d / "x.png", np.zeros((2, 2, 3)))
        assert str(d) in str(err.value)
    finally:
        d.chmod(0o700)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("ext", [".exr", ".png"])
def test_write_nonfinite_raises(tmp_path, bad, ext):
    rgb = np.ones((3, 4, 3))
    rgb[1, 2, 0] = bad
    p = tmp_path / f"bad{ext}"
    with pytest.raises(ImageError, match="finite") as err:
        write_image(p, rgb)
    assert str(p) in str(err.value)
    assert "row 1, column 2" in str(err.value)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("shape", [(4, 4), (4, 4, 4), (4, 4, 1), (0, 4, 3)])
def test_write_wrong_shape_raises(tmp_path, shape):
    p = tmp_path / "s.exr"
    with pytest.raises(ImageError, match=r"\(H, W, 3\)") as err:
        write_image(p, np.zeros(shape))
    assert str(p) in str(err.value)


# ----------------------------------------------------------------------------- atomic writes


def _old_file(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(b"OLD CONTENT, must survive")
    return p


@pytest.mark.parametrize("exc", [RuntimeError("disk on fire"), KeyboardInterrupt()])
@pytest.mark.parametrize("name", ["target.exr", "target.png"])
def test_failed_write_leaves_target_untouched_and_no_temp(tmp_path, monkeypatch, exc, name):
    target = _old_file(tmp_path, name)
    seen = {}
    original = oiio.ImageOutput.write_image

    def failing_write(self, *args, **kwargs):
        # At this point the temp file is open: check where and how it is named.
        others = [f for f in os.listdir(tmp_path) if f != name]
        seen["temps"] = others
        # Leave a truncated image in the temp file, then fail, as an interrupted write would.
        if len(others) == 1:
            with open(tmp_path / others[0], "ab") as f:
                f.write(b"\x76\x2f\x31\x01 truncated")
        raise exc

    monkeypatch.setattr(oiio.ImageOutput, "write_image", failing_write)
    with pytest.raises(type(exc)):
        write_image(target, np.ones((8, 8, 3)))
    monkeypatch.setattr(oiio.ImageOutput, "write_image", original)

    assert target.read_bytes() == b"OLD CONTENT, must survive"
    assert os.listdir(tmp_path) == [name], "temp file left behind"
    # The temp file lived in the same directory and kept the real extension last.
    stem, ext = os.path.splitext(name)
    assert len(seen["temps"]) == 1
    tmp = seen["temps"][0]
    assert tmp.startswith(f".{stem}.tmp-") and tmp.endswith(ext)


def test_oiio_reported_failure_raises_image_error(tmp_path, monkeypatch):
    target = _old_file(tmp_path, "t.exr")
    monkeypatch.setattr(oiio.ImageOutput, "write_image", lambda self, *a, **k: False)
    with pytest.raises(ImageError) as err:
        write_image(target, np.ones((2, 2, 3)))
    assert str(target) in str(err.value)
    assert target.read_bytes() == b"OLD CONTENT, must survive"
    assert os.listdir(tmp_path) == ["t.exr"]


def test_failed_layer_write_is_atomic(tmp_path, monkeypatch):
    target = _old_file(tmp_path, "layers.exr")

    def boom(self, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(oiio.ImageOutput, "write_image", boom)
    with pytest.raises(KeyboardInterrupt):
        write_exr_layers(target, {"beauty": np.ones((2, 2, 3))})
    assert target.read_bytes() == b"OLD CONTENT, must survive"
    assert os.listdir(tmp_path) == ["layers.exr"]


def test_successful_write_replaces_old_file(tmp_path):
    target = _old_file(tmp_path, "new.exr")
    rgb = np.full((3, 3, 3), 0.5, np.float32)
    write_image(target, rgb)
    np.testing.assert_array_equal(read_image(target), rgb)
    assert os.listdir(tmp_path) == ["new.exr"]
    # The usual permissions for a new file, not the private 0600 of the temp file.
    umask = os.umask(0o022)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


# ----------------------------------------------------------------------------- layers


def test_exr_layers_round_trip_with_channel_names(tmp_path):
    rng = _rng(6)
    layers = {
        "beauty": rng.random((7, 9, 3)).astype(np.float32),
        "albedo": rng.random((7, 9, 3)).astype(np.float32),
        "depth": (rng.random((7, 9)) * 100).astype(np.float32),
        "mask": rng.random((7, 9, 1)).astype(np.float32),
        "sss.direct": rng.random((7, 9, 3)),  # float64 -> stored as float32
    }
    p = tmp_path / "aov.exr"
    write_exr_layers(p, layers)

    spec, _ = _oiio_read(p)
    assert spec.format == oiio.TypeDesc("float")
    assert (spec.width, spec.height) == (9, 7)
    assert sorted(spec.channelnames) == sorted(
        ["R", "G", "B", "albedo.R", "albedo.G", "albedo.B", "depth.Y", "mask.Y",
         "sss.direct.R", "sss.direct.G", "sss.direct.B"]
    )

    back = read_exr_layers(p)
    assert set(back) == set(layers)
    np.testing.assert_array_equal(back["beauty"], layers["beauty"])
    np.testing.assert_array_equal(back["albedo"], layers["albedo"])
    assert back["depth"].shape == (7, 9)
    np.testing.assert_array_equal(back["depth"], layers["depth"])
    np.testing.assert_array_equal(back["mask"], layers["mask"][..., 0])
    np.testing.assert_array_equal(back["sss.direct"], layers["sss.direct"].astype(np.float32))
    assert all(v.dtype == np.float32 for v in back.values())
    # The plain R, G, B channels are what read_image sees.
    np.testing.assert_array_equal(read_image(p), layers["beauty"])


def test_exr_layers_without_beauty(tmp_path):
    p = tmp_path / "n.exr"
    write_exr_layers(p, {"normal": np.ones((2, 3, 3)), "z": np.zeros((2, 3))})
    spec, _ = _oiio_read(p)
    assert "R" not in spec.channelnames
    back = read_exr_layers(p)
    assert set(back) == {"normal", "z"}


@pytest.mark.parametrize(
    "layers,match",
    [
        ({"a": np.zeros((2, 2, 3)), "b": np.zeros((3, 2, 3))}, "same height and width"),
        ({"a": np.zeros((2, 2, 2))}, "must have shape"),
        ({"a": np.full((2, 2), np.nan)}, "finite"),
        ({}, "non-empty"),
        ({"": np.zeros((2, 2))}, "layer names"),
    ],
)
def test_exr_layers_invalid_input_raises(tmp_path, layers, match):
    p = tmp_path / "bad.exr"
    with pytest.raises(ImageError, match=match) as err:
        write_exr_layers(p, layers)
    assert str(p) in str(err.value)
    assert not p.exists()


def test_exr_layers_need_exr_extension(tmp_path):
    p = tmp_path / "bad.png"
    with pytest.raises(ImageError, match=r"\.exr"):
        write_exr_layers(p, {"a": np.zeros((2, 2))})
    with pytest.raises(ImageError, match="bad.png"):
        read_exr_layers(p)


def test_read_exr_layers_rejects_unknown_grouping(tmp_path):
    p = tmp_path / "uv.exr"
    _oiio_write(p, np.zeros((2, 2, 2), np.float32), names=["uv.U", "uv.V"])
    with pytest.raises(ImageError, match=r"uv\.exr.*'uv'"):
        read_exr_layers(p)


def test_encoded_png_stores_the_display_values_as_they_are(tmp_path):
    """write_image(encoded=True) stores round(255 v) for display values v (no sRGB
    transfer function on the way), clipped to [0, 1]; an EXR refuses it."""
    v = np.linspace(-0.1, 1.1, 4 * 5 * 3).reshape(4, 5, 3)
    p = tmp_path / "v.png"
    write_image(p, v, encoded=True)
    inp = oiio.ImageInput.open(str(p))
    codes = inp.read_image(format="uint8")
    inp.close()
    np.testing.assert_array_equal(np.asarray(codes).reshape(4, 5, 3), np.round(np.clip(v, 0, 1) * 255).astype(np.uint8))
    with pytest.raises(ImageError, match=r"v\.exr.*linear"):
        write_image(tmp_path / "v.exr", v, encoded=True)
    # the README's example: a normal view's x = 0 (and -1, +1) as codes 128 (0, 255)
    from glassmilk.render import view_png

    n = np.array([[[0.0, -1.0, 1.0]]])
    write_image(tmp_path / "n.png", view_png("normal", n)[0], encoded=True)
    inp = oiio.ImageInput.open(str(tmp_path / "n.png"))
    np.testing.assert_array_equal(np.asarray(inp.read_image(format="uint8")).reshape(3), [128, 0, 255])
    inp.close()


def test_exr_files_do_not_import_colour_science(tmp_path):
    """colour-science is imported where its sRGB transform is needed (a PNG's read), not
    for an EXR's write and read nor a PNG's write (OpenImageIO encodes it): its import
    takes 1-3 s (it imports matplotlib), which a command that writes an image would
    otherwise pay."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from render import read_image, write_image\n"
        "img = np.full((2, 3, 3), 0.25, np.float32)\n"
        "write_image(sys.argv[1], img)\n"
        "assert np.array_equal(read_image(sys.argv[1]), img)\n"
        "assert 'colour' not in sys.modules, 'an EXR write or read imported colour-science'\n"
        "write_image(sys.argv[2], img)\n"
        "assert 'colour' not in sys.modules, 'a PNG write imported colour-science'\n"
        "from glassmilk.render import view_png\n"
        "shown, _ = view_png('normal', np.full((2, 3, 3), 0.5, np.float32))\n"
        "write_image(sys.argv[2], shown, encoded=True)\n"
        "assert 'colour' not in sys.modules, 'a debugging view PNG imported colour-science'\n"
        "read_image(sys.argv[2])\n"
        "assert 'colour' in sys.modules\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "a.exr"), str(tmp_path / "a.png")],
                       cwd=root, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
