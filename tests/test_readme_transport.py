"""README.md's glass of milk under Whitted and path transport (the caustics on the table:
`python benchmarks/transport.py --scene glass_of_milk ...`), rerun at the README's
setting and compared with its numbers within the noise of both measurements and the
reference's. Slow: CI runs it."""

from __future__ import annotations

import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render
from _readme import README, percent, printed_to, table
from _rerun import SEED, accuracy, transport
from render._image_io import read_image
from test_render_translucent import K_SE


def _transport_claims():
    """The README's sentence "... the glass of milk's table region goes from A % to B %
    against the reference (whole image C % to D % ...; `python benchmarks/transport.py
    --scene glass_of_milk --spp S --sss-samples N`)": {(transport, region): value} and
    the settings; or the same numbers from the table that script prints, where the README
    has it ("| transport | mean error: image | table | rest | ...")."""
    with open(README, encoding="utf-8") as f:
        text = f.read()
    try:
        t = table("transport", "mean error: image", "table")
    except AssertionError:
        t = None
    if t is not None:
        flags = t.command("transport.py")
        rows = t.records("transport")
        claims = {(tr, region): percent(rows[(tr,)][t.column(col)])
                  for tr in ("whitted", "path") for region, col in (("image", "mean error: image"), ("table", "table"),
                                                                   ("rest", "rest"))}
        cells = {k: rows[(k[0],)][t.column("mean error: image" if k[1] == "image" else k[1])] for k in claims}
    else:
        m = re.search(r"table region goes from ([+-−]?[\d.]+) ?% to ([+-−]?[\d.]+) ?%.*?whole image\s+"
                      r"([+-−]?[\d.]+) ?% to ([+-−]?[\d.]+) ?%.*?`python benchmarks/transport.py([^`]*)`", text, re.S)
        assert m, "README.md: the glass of milk's Whitted/path sentence (or the transport table) is not found"
        vals = [g.replace("−", "-") for g in m.groups()[:4]]
        keys = [("whitted", "table"), ("path", "table"), ("whitted", "image"), ("path", "image")]
        cells = {k: v + "%" for k, v in zip(keys, vals)}
        claims = {k: float(v) / 100 for k, v in zip(keys, vals)}
        words = m.group(5).split()
        flags = {w: words[i + 1] for i, w in enumerate(words[:-1]) if w.startswith("--")}
    return claims, cells, flags


@pytest.mark.slow
def test_glass_of_milk_whitted_against_path_transport():
    """The glass of milk's mean error over the table's pixels (light through the glass:
    the caustics, path transport only) and the whole image, per transport, as the README
    prints them, against two renders at the README's setting (benchmarks/transport.py's
    computation: pixels whose every sample first meets the table). Bound: 4 standard
    errors of (ours + the README's single render, which has twice our average's
    variance) over the region's pixels, plus the reference's noise per pixel over
    sqrt(pixels), plus the printed digit."""
    claims, cells, flags = _transport_claims()
    assert flags.get("--scene", "glass_of_milk") == "glass_of_milk"
    spp, sss = int(flags.get("--spp", 16)), int(flags.get("--sss-samples", 8))
    ref = np.asarray(read_image(os.path.join(transport.ROOT, "tests", "data",
                                                    transport.REFERENCES["glass_of_milk"])), np.float64)
    _, ref_noise = accuracy.reference("glass_of_milk")
    checked = []
    for tr in ("whitted", "path"):
        imgs, shapes = [], []
        for i in range(2):
            img, shape = _transport_render(tr, spp, sss, SEED + i)
            imgs.append(img)
            shapes.append(shape)
        a, b = imgs
        table_px = (shapes[0] == 0) & (shapes[1] == 0)
        for region, mask in (("image", np.ones_like(table_px)), ("table", table_px), ("rest", ~table_px)):
            n = int(mask.sum())
            c = 0.5 * (a + b)
            mr = ref[mask].mean()
            me = float(c[mask].mean() / mr - 1)
            half = (0.5 * (a - b) / mr)[mask].mean(-1)
            se_ours = float(np.sqrt(np.sum(half**2)) / n)
            se_ref = ref_noise * ref.mean() / mr / np.sqrt(n)
            bound = K_SE * np.sqrt(3 * se_ours**2 + se_ref**2) + printed_to(cells.get((tr, region), "0.0%"))
            print(tr, region, n, f"ours {me:+.4f} README {claims.get((tr, region), float('nan')):+.4f} "
                  f"bound {bound:.4f}")
            if (tr, region) in claims:
                checked.append((tr, region, me, claims[tr, region], bound))
    for tr, region, me, doc, bound in checked:
        assert abs(me - doc) <= bound, f"{tr} {region}: {me:+.4f} vs README {doc:+.4f}, bound {bound:.4f}"


def _transport_render(tr: str, spp: int, sss: int, seed: int):
    from render._integrator import COMPONENTS

    scene = render.load_scene(os.path.join(transport.ROOT, "examples", "scenes", "glass_of_milk.toml"), spp=spp,
                              sss_samples=sss, transport=tr, dtype=jnp.float32)
    scene = scene.with_camera(width=scene.camera.width // 8, height=scene.camera.height // 8)
    views = {k: np.asarray(v, np.float64) for k, v in render.render(scene, jax.random.key(seed), aovs=True).items()}
    return sum(views[k] for k in COMPONENTS), views["shape"][..., 0]
