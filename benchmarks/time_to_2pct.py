"""Time for milk_sphere (its file settings, full 192x192, both cores) to reach 2 % per-pixel
relative RMSE against its own converged render, extrapolated from two independent renders
of SPP samples per pixel: the noise of one render is |a - b| / sqrt(2) per pixel, relative
to the mean of the two, RMS over the pixels that carry noise (the sphere and what it
lights; the constant background has none), and noise falls as 1/sqrt(time). Issue 5
quotes about 3 h for Mitsuba's volumetric path tracer to reach 2 % per pixel here.

    python benchmarks/time_to_2pct.py [SPP [SINGLE_SAMPLES ...]]
"""
import os, sys, time
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
import jax, jax.numpy as jnp, numpy as np
import render
spp = int(sys.argv[1]) if len(sys.argv) > 1 else 4
ss = [int(x) for x in sys.argv[2:]] or [None]
for single in ss:
    over = dict(spp=spp) | ({} if single is None else dict(single_samples=single))
    scene = render.load_scene("examples/scenes/milk_sphere.toml", dtype=jnp.float32, **over)
    st = scene.settings
    for devices in (len(jax.devices()),):
        render.render(scene, jax.random.key(0), devices=devices).block_until_ready()  # compile
        t0 = time.perf_counter(); a = np.asarray(render.render(scene, jax.random.key(1), devices=devices)); t = time.perf_counter() - t0
        b = np.asarray(render.render(scene, jax.random.key(2), devices=devices))
        m = 0.5 * (a + b)
        mask = np.any(a != b, axis=-1) & (m.mean(-1) > 0.02 * m.mean())  # pixels with noise: the sphere and what it lights
        # per-pixel relative noise of one render: |a - b| / sqrt(2) / mean
        rel = np.sqrt(np.mean(((a - b) ** 2 / 2)[mask] / np.maximum(m[mask], 1e-6) ** 2))
        t2 = t * (rel / 0.02) ** 2
        print(f"spp {spp} sss {st.sss_samples} single {st.single_samples or st.sss_samples} light {st.light_samples} "
              f"devices {devices}: {t:.2f} s per render, per-pixel rel. noise {100*rel:.1f}% -> 2% in {t2:.0f} s "
              f"({t2/60:.1f} min); vs Mitsuba's ~3 h: {3*3600/t2:.0f}x", flush=True)
