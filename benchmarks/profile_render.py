"""Where a render's time goes: camera sampling, intersection, shading, host overhead.

Regenerate (stdout and benchmarks/out/profile_render.md):

    python benchmarks/profile_render.py           # glass_sphere 256x192 16 spp; milk_sphere 48x48 4 spp
    python benchmarks/profile_render.py --quick

By timing sub-kernels, each compiled ahead of time over the same camera rays in the same
chunks as the render (chunk_size 65536):

* sampling: pixel jitter (the scene's sampler) and camera rays only;
* intersection: the above plus a chain of 1, 4 and 8 `nearest_hit` queries per camera
  ray (each from the previous hit, mirrored); the slope is the cost of one query, times
  the queries the render program runs per sample (render._bench.ray_queries_per_sample)
  = the intersection share (the same chain with the lax.scan unrolled is timed too:
  the cost of running the bounce loop as an XLA while loop);
* host overhead: a 1x1, 1 spp render of the same scene (dispatch and fixed costs);
* shading and path bookkeeping: the rest of the full render.

For translucent scenes the BSSRDF is split by ablation instead (same program with
single scattering off, 1 probe, 1 light sample). These import renderer internals
(render._geometry.nearest_hit, render._integrator.pixel_jitter, render._camera), so they
describe the integrator as of the commit that regenerated them.
"""

from __future__ import annotations

import statistics
import sys

import _common as C  # noqa: E402

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from render import _bench  # noqa: E402


def timed(fn, args, repeat):
    lowered = eqx.filter_jit(fn).lower(*args)
    compiled = lowered.compile()
    jax.block_until_ready(compiled(*args))
    ts = []
    for _ in range(repeat):
        t = __import__("time").perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(__import__("time").perf_counter() - t)
    return statistics.median(ts)


def kernels(scene, chunk=65536):
    from render._camera import camera_ray
    from render._geometry import dot, nearest_hit, slot_normal
    from render._integrator import pixel_jitter
    from render._sampling import seed_from_key

    cam = scene.camera
    spp = scene.settings.spp
    R = cam.width * cam.height * spp
    chunk = min(chunk, R)
    n_chunks = -(-R // chunk)
    ids = jnp.arange(n_chunks * chunk, dtype=jnp.uint32).reshape(n_chunks, chunk) % jnp.uint32(R)

    def rays(sc, seed, idx):
        pix, s = idx // jnp.uint32(spp), idx % jnp.uint32(spp)
        jx, jy = jax.vmap(lambda q, k: pixel_jitter(sc, seed, q, k))(pix, s)
        row = (pix // cam.width).astype(sc.dtype)
        col = (pix % cam.width).astype(sc.dtype)
        return jax.vmap(lambda r, c, x, y: camera_ray(sc.camera, r, c, x, y))(row, col, jx, jy)

    def sampling(sc, key):
        seed = seed_from_key(key)
        return jax.lax.map(lambda idx: jnp.sum(rays(sc, seed, idx)), ids)

    def hits(n, unroll=1):
        """Sampling plus a chain of n intersection queries per camera ray (each from the
        previous hit point, mirrored about the normal there) in a lax.scan, as the
        integrator runs its bounces."""

        def f(sc, key):
            seed = seed_from_key(key)

            def one(idx):
                d = rays(sc, seed, idx)

                def q(dd):
                    def step(c, _):
                        o, dd, last, acc = c
                        h = nearest_hit(sc, o, dd, last, jnp.asarray(False))
                        t = jnp.where(jnp.isfinite(h.t), h.t, 0.0)
                        p = o + t * dd
                        nrm = slot_normal(sc, p, jnp.maximum(h.slot, 0), h.part)
                        return (p, dd - 2 * dot(dd, nrm) * nrm, h.slot, acc + t), None

                    c0 = (sc.camera.eye, dd, jnp.asarray(-1, jnp.int32), jnp.zeros((), dd.dtype))
                    return jax.lax.scan(step, c0, None, length=n, unroll=unroll)[0][3]

                return jnp.sum(jax.vmap(q)(d))

            return jax.lax.map(one, ids)

        return f

    return sampling, hits


def profile_specular(name, scene, repeat):
    key = jax.random.key(0)
    sampling, hits = kernels(scene)
    full = _bench.bench(scene, repeat=repeat)
    t_full = full.render_s
    t_s = timed(sampling, (scene, key), repeat)
    ns = (1, 4, 8)
    th = [timed(hits(n), (scene, key), repeat) for n in ns]
    per_query = max(float(np.polyfit(ns, th, 1)[0]), 0.0)  # slope: seconds per query
    t_unrolled = timed(hits(8, unroll=8), (scene, key), repeat)  # the same 8 queries, loop unrolled
    q = _bench.ray_queries_per_sample(scene)
    t_int = per_query * q
    tiny = scene.with_camera(width=1, height=1).with_settings(spp=1)
    t_over = _bench.bench(tiny, repeat=max(repeat, 5)).render_s
    rest = t_full - t_s - t_int - t_over
    rows = [["full render", f"{t_full:.4f}", "100 %"],
            ["sampling + camera rays", f"{t_s:.4f}", f"{100 * t_s / t_full:.0f} %"],
            [f"intersection ({q} queries/sample x {per_query * 1e3:.1f} ms)", f"{t_int:.4f}", f"{100 * t_int / t_full:.0f} %"],
            ["host overhead (1x1 render)", f"{t_over:.4f}", f"{100 * t_over / t_full:.0f} %"],
            ["shading, Fresnel, path bookkeeping (rest)", f"{rest:.4f}", f"{100 * rest / t_full:.0f} %"]]
    note = (f"{name} {scene.camera.width}x{scene.camera.height}, {scene.settings.spp} spp; sampling + a chain of "
            f"1, 4, 8 queries per camera ray: {', '.join(f'{x:.4f}' for x in th)} s (slope = one query); "
            f"the 8 with the scan unrolled: {t_unrolled:.4f} s ({th[-1] / t_unrolled:.1f}x faster)")
    return rows, note


def profile_translucent(path, scale, repeat):
    def t(**kw):
        ss = kw.pop("single_scattering", None)
        scene = _bench.load_variant(path, scale=scale, spp=4, single_scattering=ss, dtype=jnp.float32, **kw)
        return _bench.bench(scene, repeat=repeat).render_s, scene

    t_full, scene = t()
    s = scene.settings
    t_noss, _ = t(single_scattering=False)
    t_noss_1, _ = t(single_scattering=False, sss_samples=1)
    t_noss_1_1, _ = t(single_scattering=False, sss_samples=1, light_samples=1)
    N, K = s.sss_samples, _bench.n_light_samples(scene)
    rows = [["full render", f"{t_full:.4f}", "100 %"],
            [f"single scattering ({N} samples)", f"{t_full - t_noss:.4f}", f"{100 * (t_full - t_noss) / t_full:.0f} %"],
            [f"diffusion: {N - 1} more probe points (each a probe ray, {K} shadow rays, the profile)",
             f"{t_noss - t_noss_1:.4f}", f"{100 * (t_noss - t_noss_1) / t_full:.0f} %"],
            ["the rest with 1 probe point (camera path, 1 probe, its light samples)", f"{t_noss_1:.4f}",
             f"{100 * t_noss_1 / t_full:.0f} %"],
            ["  of which: light samples beyond 1 per light", f"{t_noss_1 - t_noss_1_1:.4f}",
             f"{100 * (t_noss_1 - t_noss_1_1) / t_full:.0f} %"]]
    return rows, f"{C.stem(path)} {scene.camera.width}x{scene.camera.height}, 4 spp, file settings (sss {N}, light samples {s.light_samples})"


def main(argv=None):
    p = C.parser(__doc__)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    clock = C.Clock()
    head = f"# where the time goes ({'quick' if args.quick else 'full'} run) on {C.machine_line()}\n"
    print(head)
    out = [head]
    gs = C.scene_paths(["glass_sphere"])[0]
    scene = _bench.load_variant(gs, scale=0.25 if args.quick else 1.0, spp=4 if args.quick else 16, dtype=jnp.float32)
    rows, note = profile_specular("glass_sphere", scene, args.repeat)
    t = f"## glass_sphere\n\n{note}\n\n" + C.table(["part", "seconds", "share"], rows) + "\n"
    print(t, flush=True)
    out.append(t)
    ms = C.scene_paths(["milk_sphere"])[0]
    rows, note = profile_translucent(ms, 1 / 8 if args.quick else 1 / 4, args.repeat)
    t = f"## milk_sphere (ablation)\n\n{note}\n\n" + C.table(["part", "seconds", "share"], rows) + "\n"
    print(t)
    out.append(t)
    C.write_text("quick_profile_render.md" if args.quick else "profile_render.md", "\n".join(out))
    print(f"total {clock():.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
