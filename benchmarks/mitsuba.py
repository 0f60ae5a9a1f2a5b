"""Optional cross-check against Mitsuba 3: glass_sphere at 16 spp rendered by our
renderer and by Mitsuba's LLVM backend with a Python-defined integrator of exactly our
transport, same machine, same run; prints the time ratio ours / Mitsuba.

Regenerate (stdout and benchmarks/out/mitsuba.md):

    pip install -e '.[validate]'          # mitsuba + drjit (optional, never required)
    apt-get install libllvm19             # Debian 12: a libLLVM recent enough for drjit
    python benchmarks/mitsuba.py          # finds libLLVM itself, or set DRJIT_LIBLLVM_PATH
    python benchmarks/mitsuba.py --quick  # 64x48, 3 timed renders
    python benchmarks/mitsuba.py --old main  # and ours at another revision, in the same run

Without mitsuba (or without a usable libLLVM) it prints why and exits 0.

The transport (/work/shared/references/README.md, "glass_sphere_whitted"): specular
chains from the camera with a Fresnel-chosen reflection or refraction of weight 1, up to
max_depth = 8 specular events; at the diffuse (checkered) floor, next-event estimation to
the point light with a shadow ray blocked by every shape, then stop; no environment.
Mitsuba uses a box pixel filter and its independent sampler; ours its default (CMJ) and,
for a like-for-like sampler, independent too; ours on one device and on both cores (two
host devices), Mitsuba on every core. The floor is Mitsuba's rectangle scaled to
2000 x 2000 units (ours is an infinite plane: they differ only in pixels at the horizon).
Times are medians after compilation (Mitsuba's first render JIT-compiles its kernels;
ours is compiled ahead of time); both backends use every core.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import sys
import tempfile

import _common as C  # noqa: E402
from _mitsuba import child_env, in_subprocess as _run_child, parse_args, sensor, start_llvm_variant, time_renders
from compile_time import tree_of

SCENE = "glass_sphere"
dr = mi = None  # drjit and mitsuba, imported in the child process only


# -- the Mitsuba side (child process) ---------------------------------------------------------
def mitsuba_child(spec) -> dict:
    global dr, mi  # module globals: @dr.syntax recompiles `sample` without its closure
    dr, mi = start_llvm_variant()
    import tomllib

    with open(C.scene_paths([SCENE])[0], "rb") as f:
        sd = tomllib.load(f)
    cam = sd["camera"]
    W, H = spec["width"], spec["height"]
    light = sd["lights"][0]
    floor = sd["materials"]["floor"]
    checker = floor["checker"]
    sph = next(s for s in sd["shapes"] if s["type"] == "sphere")
    ior = sd["materials"]["glass"]["ior"]
    max_depth = sd["render"].get("max_depth", 8)

    class Whitted(mi.SamplingIntegrator):
        """Our transport: Fresnel-chosen specular chains, NEE to the point light at the
        diffuse floor, shadow rays blocked by every shape."""

        def __init__(self, props):
            super().__init__(props)
            self.light_p = mi.Point3f(*light["position"])
            self.intensity = mi.Color3f(light["intensity"])
            self.a0 = mi.Color3f(floor["albedo"])
            self.a1 = mi.Color3f(*checker["albedo"])
            self.size = float(checker["size"])
            self.ior = float(ior)
            self.max_depth = int(max_depth)

        @dr.syntax
        def sample(self, scene, sampler, ray, medium=None, active=True):
            ray = mi.Ray3f(ray)
            L = mi.Color3f(0.0)
            thr = mi.Color3f(1.0)
            depth = mi.UInt32(0)
            active = mi.Bool(active)
            while active:
                si = scene.ray_intersect(ray, active)
                active &= si.is_valid()
                glass = active & mi.has_flag(si.bsdf().flags(), mi.BSDFFlags.DeltaTransmission)
                diffuse = active & ~glass
                # diffuse floor: next-event estimation to the point light, then stop
                v = self.light_p - si.p
                d2 = dr.squared_norm(v)
                wl = v * dr.rsqrt(d2)
                n = si.n
                n_f = dr.select(dr.dot(n, -ray.d) >= 0, n, -n)
                cos = dr.maximum(dr.dot(n_f, wl), 0.0)
                shadow = si.spawn_ray_to(self.light_p)
                vis = ~scene.ray_test(shadow, diffuse)
                u = si.p.x
                vv = -si.p.z  # v = normal x u = (0, 1, 0) x (1, 0, 0)
                k = dr.floor(u / self.size) + dr.floor(vv / self.size)
                parity = k - 2.0 * dr.floor(k * 0.5)
                albedo = dr.select(dr.abs(parity) > 0.5, self.a1, self.a0)
                L += dr.select(diffuse & vis, thr * albedo * dr.inv_pi * self.intensity * cos / d2, 0.0)
                # glass: reflect with probability F, refract otherwise (weight 1)
                cos_i = mi.Frame3f.cos_theta(si.wi)
                F, cos_t, eta_it, eta_ti = mi.fresnel(cos_i, self.ior)
                refl = sampler.next_1d(glass) < F
                wo = dr.select(refl, mi.reflect(si.wi), mi.refract(si.wi, cos_t, eta_ti))
                ray = si.spawn_ray(si.to_world(wo))
                depth += dr.select(glass, 1, 0)
                active = glass & (depth <= self.max_depth)
            return L, mi.Bool(True), []

    mi.register_integrator("whitted_glassmilk", lambda props: Whitted(props))
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "whitted_glassmilk"},
        "sensor": sensor(mi, cam, W, H, spec["spp"]),
        "sphere": {"type": "sphere", "center": sph["center"], "radius": float(sph["radius"]),
                   "bsdf": {"type": "dielectric", "int_ior": float(ior), "ext_ior": 1.0}},
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(1000.0),
                  "bsdf": {"type": "diffuse"}},
    })

    first, times, arr = time_renders(dr, mi, scene, spec["spp"], spec["repeat"])
    path = C.out_path(f"mitsuba_{SCENE}_{W}x{H}_{spp_tag(spec)}.exr")
    from render._image_io import write_image

    write_image(path, arr)
    return dict(first_s=first, times=times, median_s=statistics.median(times), image=path,
                mitsuba=mi.__version__, drjit=dr.__version__, libllvm=os.environ.get("DRJIT_LIBLLVM_PATH"))


def spp_tag(spec):
    return f"{spec['spp']}spp"


# -- our side (child process) -----------------------------------------------------------------
def ours_child(spec) -> dict:
    if spec.get("tree"):  # another revision's renderer (--old)
        sys.path.insert(0, spec["tree"])
    import jax.numpy as jnp
    import numpy as np

    from render import _bench
    from render._image_io import write_image

    scene = _bench.load_variant(C.scene_paths([SCENE])[0], width=spec["width"], height=spec["height"],
                                spp=spec["spp"], sampler=spec["sampler"], dtype=jnp.float32)
    devices = spec.get("devices", 1)
    r = _bench.bench(scene, repeat=spec["repeat"], devices=devices)
    img = np.asarray(_bench.compile_render(scene, devices=devices)(scene, _bench.pass_key(scene, 1)))
    path = C.out_path(f"ours_{SCENE}_{spec['width']}x{spec['height']}_{spp_tag(spec)}_{spec['sampler']}_{devices}dev.exr")
    write_image(path, img)
    return dict(compile_s=r.compile_s, times=r.times, median_s=r.render_s, image=path)


def in_subprocess(kind, spec):
    return _run_child(__file__, kind, spec, env=child_env(spec.get("devices", 1)))


def main(argv=None):
    if argv is None and len(sys.argv) > 2 and sys.argv[1] == "--child":
        kind, spec = sys.argv[2], json.loads(sys.argv[3])
        print(json.dumps(mitsuba_child(spec) if kind == "mitsuba" else ours_child(spec)))
        return 0
    args = parse_args(__doc__, argv, "mitsuba.py")
    if args is None:
        return 0
    from render._metrics import block_average, relative_rmse
    from render._image_io import read_image

    clock = C.Clock()
    W, H = (64, 48) if args.quick else (256, 192)
    rep = 3 if args.quick else 5
    spec = dict(width=W, height=H, spp=16, repeat=rep)
    head = f"# ours vs Mitsuba 3 ({'quick' if args.quick else 'full'} run) on {C.machine_line()}\n"
    print(head, flush=True)
    tmp = tempfile.mkdtemp(prefix="mitsuba_")
    sides = {"ours (cmj)": dict(sampler="cmj"), "ours (independent)": dict(sampler="independent"),
             "ours (cmj), 2 devices": dict(sampler="cmj", devices=2)}
    if args.old:
        old_tree = tree_of(args.old, tmp, "old")
        sides[f"ours at {args.old} (cmj)"] = dict(sampler="cmj", tree=old_tree)
        sides[f"ours at {args.old} (cmj), 2 devices"] = dict(sampler="cmj", devices=2, tree=old_tree)
    sides["mitsuba"] = None
    runs = {k: [] for k in sides}
    info = {}
    rounds = 1 if args.quick else args.rounds
    for rnd in range(rounds):
        for label, side in sides.items():
            if side is None:
                r = in_subprocess("mitsuba", spec)
            else:
                r = in_subprocess("ours", dict(spec, **side))
            runs[label].append(r)
            info[label] = r
            print(f"  round {rnd + 1} {label}: median {r['median_s']:.4f} s of {r['times']}", flush=True)
    med = {k: statistics.median([t for r in v for t in r["times"]]) for k, v in runs.items()}
    m = med["mitsuba"]
    samples = W * H * spec["spp"]
    ref_path = "/work/shared/references/glass_sphere_whitted.exr"
    rows = []
    for k in runs:
        img = read_image(info[k]["image"])
        row = [k, f"{med[k]:.4f}", f"{samples / med[k]:.3g}", f"{med[k] / m:.2f}"]
        if (W, H) == (256, 192) and os.path.exists(ref_path):
            ref = read_image(ref_path)
            row.append(f"{100 * relative_rmse(img, ref, block=8):.2f} %")
        else:
            row.append("-")
        rows.append(row)
    tab = C.table(["renderer", "median s (16 spp)", "camera samples/s", "time / Mitsuba", "rel. RMSE vs reference (8x8)"], rows)
    shutil.rmtree(tmp, ignore_errors=True)
    mi_img = read_image(info["mitsuba"]["image"])
    ours_img = read_image(info["ours (independent)"]["image"])
    k = 8 if W >= 128 else 4
    agree = relative_rmse(block_average(ours_img, k), block_average(mi_img, k))
    lines = [head, f"glass_sphere at {W}x{H}, 16 spp; Mitsuba {info['mitsuba']['mitsuba']} (drjit "
                   f"{info['mitsuba']['drjit']}, libLLVM {info['mitsuba']['libllvm']}), llvm_ad_rgb; "
                   f"Mitsuba's first (JIT) render {runs['mitsuba'][0]['first_s']:.2f} s, our compile "
                   f"{runs['ours (cmj)'][0]['compile_s']:.2f} s; medians over {rounds} round(s) x {rep} renders\n",
             tab, "",
             f"ours vs Mitsuba image, {k}x{k} blocks: relative RMSE {100 * agree:.2f} % (both 16 spp: mostly noise)",
             "", f"**time ratio ours / Mitsuba: {med['ours (cmj)'] / m:.2f} (cmj), {med['ours (independent)'] / m:.2f} "
                 f"(independent), {med['ours (cmj), 2 devices'] / m:.2f} (cmj, 2 devices)**"]
    if args.old:
        lines.append(f"**render time, this tree / {args.old}: {med['ours (cmj)'] / med[f'ours at {args.old} (cmj)']:.2f} "
                     f"(1 device), {med['ours (cmj), 2 devices'] / med[f'ours at {args.old} (cmj), 2 devices']:.2f} "
                     f"(2 devices)**")
    text = "\n".join(lines)
    print(text)
    C.write_text("quick_mitsuba.md" if args.quick else "mitsuba.md", text + "\n")
    C.write_json("quick_mitsuba.json" if args.quick else "mitsuba.json",
                 dict(runs=runs, medians=med, agree=agree, seconds=clock(), machine=C.machine_line()))
    print(f"\ntotal {clock():.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
