"""Optional cross-check against Mitsuba 3: the random walk on milk_sphere, scattering
events per second, ours against Mitsuba's LLVM backend, same machine, same run.

Regenerate (stdout and benchmarks/out/mitsuba_walk.md):

    pip install -e '.[validate]'               # mitsuba + drjit (optional, never required)
    apt-get install libllvm19                  # Debian 12: a libLLVM recent enough for drjit
    python benchmarks/mitsuba_walk.py          # 192x192 at 4 spp, 2 rounds x 3 renders
    python benchmarks/mitsuba_walk.py --quick  # 48x48, 1 round
    python benchmarks/mitsuba_walk.py --old main  # and ours at another revision, in the same run

Without mitsuba (or without a usable libLLVM) it prints why and exits 0.

milk_sphere (examples/scenes/milk_sphere.toml: a sphere of whole milk, ior 1.3, under a
uniform sky and a sphere lamp) at its full 192x192, where the shared Mitsuba reference
(milk_sphere_volpath.exr, 4980 spp) applies. The renderers, alternated round by round:

* **ours**: `sss_model = "random_walk"` (render/_random_walk.py), the file's settings
  otherwise (Whitted transport, no next-event estimation in the walk: `walk_nee = false`,
  automatic chunk size and compaction), float32, on one device and on both cores (two
  host devices); events per path from the `walk_events` AOV of one more render.
* **Mitsuba, our walk**: a Python-defined integrator of exactly our walk's transport (one
  colour channel per walk, chosen uniformly, samples every free flight; the path weight
  is the balance heuristic over the three channels, as `volpathmis`; Fresnel-chosen
  reflection or refraction of weight 1 at the boundary; Russian roulette after every
  scattering event with survival min(1, max throughput); the sky and the lamp add where
  the path meets them). It returns the scattering events of each path as an AOV, so its
  events per path are counted, not assumed.
* **Mitsuba `volpathmis`** (C++), with Russian roulette off (`rr_depth` above any walk:
  the setting that agrees with the reference) and at its default (`rr_depth = 5`, survival
  at most 0.95 per event: long walks are cut short and the survivors carry large weights,
  so that a render of few samples is biased low in practice). It next-event-estimates the
  lamp at every scattering event with a shadow ray that the milk's own dielectric
  boundary blocks, so each event costs two ray queries to our walk's one. It has no event
  counter: its events per path are not measured (with RR off they are the same walk's:
  the Python integrator's figure is printed beside it, marked).

Each row: median render time after compilation (Mitsuba: after its first, JIT-compiling
render), camera samples/s, events per path, events/s, and the image's mean and 8x8-block
relative RMSE against the reference (at 4 spp the RMSE is mostly this render's noise).
"""

from __future__ import annotations

import os
import shutil
import statistics
import sys
import tempfile

import _common as C  # noqa: E402
from _mitsuba import child_env, in_subprocess, parse_args, sensor, start_llvm_variant, time_renders
from compile_time import tree_of

SCENE = "milk_sphere"
REFERENCE = "/work/shared/references/milk_sphere_volpath.exr"
dr = mi = None  # drjit and mitsuba, imported in the child process only


def medium_of(scene) -> dict:
    """The Mitsuba side's description of milk_sphere, from our own loader: per scene
    unit (mm), the random walk's coefficients."""
    import numpy as np

    from render import _random_walk

    m = _random_walk.media(scene)
    if m.sigma_s.shape[0] != 1 or float(np.max(np.abs(np.asarray(m.g)))) != 0.0:
        raise SystemExit(f"{SCENE}: expected one isotropic random-walk medium, got {m}")
    return dict(sigma_s=[float(v) for v in np.asarray(m.sigma_s)[0]],
                sigma_t=[float(v) for v in np.asarray(m.sigma_t)[0]], ior=float(np.asarray(m.ior)[0]))


# -- the Mitsuba side (child process) -----------------------------------------------------------
def mitsuba_child(spec) -> dict:
    global dr, mi  # module globals: @dr.syntax recompiles `sample` without its closure
    dr, mi = start_llvm_variant()
    import tomllib

    import numpy as np

    with open(C.scene_paths([SCENE])[0], "rb") as f:
        sd = tomllib.load(f)
    cam, med = sd["camera"], spec["medium"]
    env = next(lt for lt in sd["lights"] if lt["type"] == "environment")
    lamp = next(lt for lt in sd["lights"] if lt["type"] == "sphere")
    ball = next(s for s in sd["shapes"] if s["type"] == "sphere")
    W, H = spec["width"], spec["height"]
    cap = sd.get("render", {}).get("walk_events", 4096)

    class Walk(mi.SamplingIntegrator):
        """Our walk's transport (render/_random_walk.py, Whitted transport, no NEE)."""

        def __init__(self, props):
            super().__init__(props)
            self.s_t = mi.Color3f(med["sigma_t"])
            self.s_s = mi.Color3f(med["sigma_s"])
            self.ior = med["ior"]
            self.env = mi.Color3f(float(env["radiance"]))
            self.cap = int(cap)

        def aov_names(self):
            return ["events"]

        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            ray = mi.Ray3f(ray)
            L = mi.Color3f(0.0)
            thr = mi.Color3f(1.0)
            ratios = mi.Color3f(1.0)  # the channels' sampling densities of the walk, over their mean
            inside = mi.Bool(False)
            events = mi.Float(0.0)
            iters = mi.UInt32(0)
            ch = mi.UInt32(dr.minimum(sampler.next_1d() * 3.0, 2.0))  # the walk's channel
            s_ch = dr.select(ch == 0, self.s_t[0], dr.select(ch == 1, self.s_t[1], self.s_t[2]))
            active = mi.Bool(active)
            while active:
                si = scene.ray_intersect(ray, active)
                t = -dr.log(1.0 - sampler.next_1d(active)) / s_ch
                scatter = active & inside & (t < si.t)
                surface = active & ~scatter
                # the flight: scattering at t, or reaching the surface at si.t
                att = dr.exp(-self.s_t * dr.select(scatter, t, si.t))
                dens = dr.select(scatter, self.s_t * att, att)
                f = dr.select(scatter, self.s_s * att, att)
                m = (ratios[0] * dens[0] + ratios[1] * dens[1] + ratios[2] * dens[2]) / 3.0
                flight = active & inside & (m > 0)
                thr = dr.select(flight, thr * f / m, thr)
                ratios = dr.select(flight, ratios * dens / m, ratios)
                events += dr.select(scatter, 1.0, 0.0)
                q = dr.minimum(dr.maximum(dr.maximum(thr[0], thr[1]), thr[2]), 1.0)
                survive = scatter & (sampler.next_1d(active) < q)
                thr = dr.select(survive, thr / q, thr)
                d_sc = mi.warp.square_to_uniform_sphere(sampler.next_2d(active))
                x = ray(t)
                # the surface: the sky, the lamp, or the milk's boundary (Fresnel choice)
                valid = si.is_valid()
                L += dr.select(surface & ~valid, thr * self.env, 0.0)
                milk = surface & valid & mi.has_flag(si.bsdf().flags(), mi.BSDFFlags.DeltaTransmission)
                light = surface & valid & ~milk
                L += dr.select(light, thr * si.emitter(scene, light).eval(si, light), 0.0)
                F, cos_t, eta_it, eta_ti = mi.fresnel(mi.Frame3f.cos_theta(si.wi), self.ior)
                refl = sampler.next_1d(milk) < F
                wo = dr.select(refl, mi.reflect(si.wi), mi.refract(si.wi, cos_t, eta_ti))
                out = si.spawn_ray(si.to_world(wo))
                inside = dr.select(milk & ~refl, ~inside, inside)
                ray = mi.Ray3f(dr.select(scatter, x, out.o), dr.select(scatter, d_sc, out.d))
                iters += 1
                active = (survive | milk) & (events < self.cap) & (iters < 4 * self.cap + 64)
            return L, mi.Bool(True), [events]

    mi.register_integrator("walk_glassmilk", lambda props: Walk(props))
    integrator = {"walk": {"type": "walk_glassmilk"},
                  "volpathmis": {"type": "volpathmis", "max_depth": -1, "rr_depth": 1 << 30},
                  "volpathmis_rr5": {"type": "volpathmis", "max_depth": -1, "rr_depth": 5}}[spec["integrator"]]
    scale = max(med["sigma_t"])
    scene = mi.load_dict({
        "type": "scene",
        "integrator": integrator,
        "sensor": sensor(mi, cam, W, H, spec["spp"]),
        "milk": {"type": "sphere", "center": ball["center"], "radius": float(ball["radius"]),
                 "bsdf": {"type": "dielectric", "int_ior": med["ior"], "ext_ior": 1.0},
                 "interior": {"type": "homogeneous", "scale": scale,
                              "sigma_t": {"type": "rgb", "value": [v / scale for v in med["sigma_t"]]},
                              "albedo": {"type": "rgb", "value": [s / t for s, t in zip(med["sigma_s"], med["sigma_t"])]},
                              "phase": {"type": "isotropic"}}},
        "lamp": {"type": "sphere", "center": lamp["center"], "radius": float(lamp["radius"]),
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": float(lamp["radiance"])}}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": float(env["radiance"])}},
    })

    first, times, arr = time_renders(dr, mi, scene, spec["spp"], spec["repeat"])
    events = float(np.mean(arr[..., 3], dtype=np.float64)) if arr.shape[-1] > 3 else None
    path = C.out_path(f"mitsuba_{spec['integrator']}_{SCENE}_{W}x{H}_{spec['spp']}spp.exr")
    from render._image_io import write_image

    write_image(path, arr[..., :3])
    return dict(first_s=first, times=times, median_s=statistics.median(times), image=path, events_per_path=events,
                mitsuba=mi.__version__, drjit=dr.__version__, libllvm=os.environ.get("DRJIT_LIBLLVM_PATH"))


# -- our side (child process) -------------------------------------------------------------------
def ours_child(spec) -> dict:
    if spec.get("tree"):  # another revision's renderer (--old)
        sys.path.insert(0, spec["tree"])
    import jax
    import jax.numpy as jnp
    import numpy as np

    from render import _bench, render
    from render._image_io import write_image

    scene = _bench.load_variant(C.scene_paths([SCENE])[0], width=spec["width"], height=spec["height"],
                                spp=spec["spp"], sss_model="random_walk", dtype=jnp.float32)
    devices = spec["devices"]
    r = _bench.bench(scene, repeat=spec["repeat"], devices=devices)
    c = _bench.compile_render(scene, devices=devices)
    img = np.asarray(c(scene, _bench.pass_key(scene, 1)))
    aov = jax.jit(lambda s, k: render(s, k, aovs=True, devices=devices))(scene, _bench.pass_key(scene, 1))
    events = float(np.mean(np.asarray(aov["walk_events"], np.float64)))
    path = C.out_path(f"ours_walk_{SCENE}_{spec['width']}x{spec['height']}_{spec['spp']}spp_{devices}dev.exr")
    write_image(path, img)
    return dict(compile_s=r.compile_s, times=r.times, median_s=r.render_s, image=path, events_per_path=events,
                chunk_size=scene.settings.chunk_size)


def main(argv=None):
    import json

    if argv is None and len(sys.argv) > 2 and sys.argv[1] == "--child":
        kind, spec = sys.argv[2], json.loads(sys.argv[3])
        print(json.dumps(mitsuba_child(spec) if kind == "mitsuba" else ours_child(spec)))
        return 0
    def more(p):
        p.add_argument("--spp", type=int, default=4, help="samples per pixel of every renderer (default 4)")
        p.add_argument("--repeat", type=int, default=3, help="timed renders per renderer and round (default 3)")

    args = parse_args(__doc__, argv, "mitsuba_walk.py", more)
    if args is None:
        return 0
    import jax.numpy as jnp
    import numpy as np

    import render
    from render._image_io import read_image
    from render._metrics import block_average, relative_rmse

    clock = C.Clock()
    W = H = 48 if args.quick else 192
    rounds = 1 if args.quick else args.rounds
    rep = 2 if args.quick else args.repeat
    medium = medium_of(render.load_scene(C.scene_paths([SCENE])[0], sss_model="random_walk", dtype=jnp.float32))
    spec = dict(width=W, height=H, spp=args.spp, repeat=rep, medium=medium)
    head = f"# random walk, ours vs Mitsuba 3 ({'quick' if args.quick else 'full'} run) on {C.machine_line()}\n"
    print(head, flush=True)
    tmp = tempfile.mkdtemp(prefix="mitsuba_walk_")
    old_tree = tree_of(args.old, tmp, "old") if args.old else None
    labels = {"ours, 1 device": ("ours", 1), "ours, 2 devices": ("ours", 2)}
    if old_tree:
        labels.update({f"ours at {args.old}, 1 device": ("old", 1), f"ours at {args.old}, 2 devices": ("old", 2)})
    labels.update({
              "Mitsuba, our walk (Python integrator)": ("mitsuba", "walk"),
              "Mitsuba volpathmis, RR off": ("mitsuba", "volpathmis"),
              "Mitsuba volpathmis, rr_depth 5 (default)": ("mitsuba", "volpathmis_rr5")})
    runs = {k: [] for k in labels}
    for rnd in range(rounds):
        for label, (kind, arg) in labels.items():
            if kind in ("ours", "old"):
                tree = dict(tree=old_tree) if kind == "old" else {}
                r = in_subprocess(__file__, "ours", dict(spec, devices=arg, **tree), env=child_env(arg))
            else:
                r = in_subprocess(__file__, "mitsuba", dict(spec, integrator=arg), env=child_env(1))
            runs[label].append(r)
            print(f"  round {rnd + 1} {label}: median {r['median_s']:.3f} s of {[round(t, 3) for t in r['times']]}",
                  flush=True)
    med = {k: statistics.median([t for r in v for t in r["times"]]) for k, v in runs.items()}
    ref = read_image(REFERENCE) if (W, H) == (192, 192) and os.path.exists(REFERENCE) else None
    walk_events = runs["Mitsuba, our walk (Python integrator)"][-1]["events_per_path"]
    m = med["Mitsuba, our walk (Python integrator)"]
    samples = W * H * args.spp
    rows, rate = [], {}
    for k in runs:
        last = runs[k][-1]
        ev, mark = last["events_per_path"], ""
        if ev is None and "RR off" in k:
            ev, mark = walk_events, " (a)"
        rate[k] = samples * ev / med[k] if ev is not None else None
        img = read_image(last["image"])
        acc = ["-", "-"]
        if ref is not None:
            acc = [f"{100 * (float(np.mean(img, dtype=np.float64)) / float(np.mean(ref, dtype=np.float64)) - 1):+.2f} %",
                   f"{100 * relative_rmse(block_average(img, 8), block_average(ref, 8)):.1f} %"]
        rows.append([k, f"{med[k]:.3f}", f"{samples / med[k]:.3g}", "-" if ev is None else f"{ev:.2f}{mark}",
                     "-" if ev is None else f"{rate[k]:.3g}{mark}", f"{med[k] / m:.2f}"] + acc)
    tab = C.table(["renderer", f"median s ({args.spp} spp)", "camera samples/s", "events/path", "events/s",
                   "time / Mitsuba (our walk)", "mean vs reference", "8x8 rel. RMSE vs reference"], rows)
    mw = "Mitsuba, our walk (Python integrator)"
    info = runs[mw][0]
    ours = runs["ours, 1 device"][0]
    lines = [head, f"{SCENE} at {W}x{H}, {args.spp} spp, random walk; Mitsuba {info['mitsuba']} (drjit "
                   f"{info['drjit']}, libLLVM {info['libllvm']}), llvm_ad_rgb on every core; Mitsuba's first (JIT) "
                   f"render of our walk {info['first_s']:.2f} s, our compile {ours['compile_s']:.1f} s (chunk "
                   f"{ours['chunk_size'] or 'auto'}); medians over {rounds} round(s) x {rep} renders\n", tab, "",
             "(a) not counted (volpathmis has no event counter): the Python integrator's events per path, "
             "the same walk's with RR off; with rr_depth 5 the walks are cut short, by how much is not measured", "",
             f"**events/s, ours / Mitsuba (our walk): {rate['ours, 1 device'] / rate[mw]:.3f} (1 device), "
             f"{rate['ours, 2 devices'] / rate[mw]:.3f} (2 devices)**"]
    if old_tree:
        lines.append(f"**render time, this tree / {args.old}: {med['ours, 1 device'] / med[f'ours at {args.old}, 1 device']:.2f} "
                     f"(1 device), {med['ours, 2 devices'] / med[f'ours at {args.old}, 2 devices']:.2f} (2 devices)**")
    text = "\n".join(lines)
    print(text)
    C.write_text("quick_mitsuba_walk.md" if args.quick else "mitsuba_walk.md", text + "\n")
    C.write_json("quick_mitsuba_walk.json" if args.quick else "mitsuba_walk.json",
                 dict(runs=runs, medians=med, seconds=clock(), machine=C.machine_line()))
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"\ntotal {clock():.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
