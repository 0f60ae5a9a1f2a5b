"""The derivative of every pixel with respect to the red absorption coefficient of milk,
d L / d sigma_a[R], on examples/scenes/milk_sphere.toml, by forward-mode autodiff
(one jax.jvp through the whole render, common random numbers).

Raising red absorption darkens the red channel everywhere on the milk (the derivative
is negative or 0), most in absolute terms on the lit side towards the lamp, where most
light leaves. Green and blue do not depend on red sigma_a (their derivative is exactly
0). The colour range is set by the 99th percentile of |derivative| (a few noisy pixels
go beyond it).
The derivative is that of the expected image with the BSSRDF samples held fixed (sheet
sec. 3.4 rule (a)); see docs/fitting.md.

Writes gradient_image.png (the red channel of the derivative, times sigma_a[R], i.e.
d L / d log sigma_a[R], as a signed RdBu map with a colour bar), gradient_image.exr (the
raw derivative d L / d sigma_a[R] for R, G, B, in radiance per 1/mm) and
gradient_image_render.png (the image itself), and prints the time.

    python examples/gradient_image.py           # 192x192, 16 spp, 16 BSSRDF samples
    python examples/gradient_image.py --quick   # 24x24, 1 spp
"""

from __future__ import annotations

import os
import time

import numpy as np

from _example_common import load, parser, script_main


def main(argv=None):
    p = parser(__doc__)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import render
    from render import write_image

    scene = load("milk_sphere.toml", args, sss_samples=16)
    key = jax.random.key(scene.settings.seed)
    sa = scene.material_params("milk")["sigma_a"]

    @jax.jit
    def image_and_derivative(sa, tangent):
        return jax.jvp(lambda a: render.render(scene.with_material("milk", sigma_a=a), key), (sa,), (tangent,))

    cam, st = scene.camera, scene.settings
    print(f"gradient_image: {cam.width}x{cam.height}, spp {st.spp}, sss_samples {st.sss_samples}; "
          f"d image / d sigma_a[R] at sigma_a = {np.asarray(sa).tolist()} 1/mm", flush=True)
    t0 = time.perf_counter()
    img, d = image_and_derivative(sa, jnp.array([1.0, 0.0, 0.0], sa.dtype))
    img, d = np.asarray(img), np.asarray(d)
    seconds = time.perf_counter() - t0
    if not (np.all(np.isfinite(img)) and np.all(np.isfinite(d))):
        raise SystemExit("gradient_image: non-finite values in the image or its derivative")

    os.makedirs(args.out, exist_ok=True)
    exr = os.path.join(args.out, "gradient_image.exr")
    png = os.path.join(args.out, "gradient_image.png")
    render_png = os.path.join(args.out, "gradient_image_render.png")
    write_image(exr, d)
    write_image(render_png, img)
    log_d = d[..., 0] * float(sa[0])  # d L_R / d log sigma_a[R]
    lim = float(np.percentile(np.abs(log_d), 99)) or float(np.max(np.abs(log_d))) or 1.0

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.6, 4.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    im = ax.imshow(log_d, cmap="RdBu", vmin=-lim, vmax=lim, interpolation="nearest")
    ax.set_title("d L_red / d log sigma_a[red] (milk)")
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, label="radiance per unit log sigma_a")
    fig.tight_layout()
    fig.savefig(png)
    print(f"gradient_image: jvp in {seconds:.1f} s (compile included); red derivative in [{log_d.min():.4g}, "
          f"{log_d.max():.4g}] per unit log sigma_a; green/blue max |d| = {np.abs(d[..., 1:]).max():.3g}; "
          f"wrote {png}, {exr} and {render_png}", flush=True)
    return {"png": png, "exr": exr, "render_png": render_png, "image": img, "derivative": d, "seconds": seconds}


if __name__ == "__main__":
    script_main(main)
