"""Held values (`render/_staging.py` `hold`): the compiled program, compile time and render
time with and without them, per scene.

    python benchmarks/held_values.py                                   # the default scenes, 2 rounds
    python benchmarks/held_values.py --scenes milk_sphere glass_sphere --rounds 3
    python benchmarks/held_values.py --case milk_sphere:random_walk    # a scene with its model overridden

Each measurement is a fresh process of this tree: it loads the scene with its own [render]
settings, the camera at `--scale` of its size in each direction (default 1/8), sets
`_staging.HOLD`, compiles the render ahead of time on one device
(`render._bench.compile_render`, never from a cache) with XLA's dump of the compiled
program (`--xla_dump_to`, a temporary directory), renders it once apart and `--repeat`
times more. The two settings alternate case by case over `--rounds` rounds (the order
reversed every other round). The table gives, per case and setting, the program's size
(lines of LLVM IR before LLVM's optimisation, XLA fusions, conditionals, and the fusions
that hold the random numbers' hash, counted by its first multiplier 0x7FEB352D), the
medians over the rounds of XLA's compile time (wall), the process's CPU time for trace,
lowering and compile, and the median render time, and the largest |held - plain| pixel
difference.

The table (markdown) goes to stdout and benchmarks/out/held_values.md, the raw results to
benchmarks/out/held_values.json.
"""

from __future__ import annotations

import glob
import json
import os
import statistics
import subprocess
import sys
import tempfile

import _common as C  # noqa: E402  (puts the repository root on sys.path)

DEFAULT_CASES = ["glass_sphere", "milk_sphere", "milk_sphere:random_walk", "glass_of_milk"]

WORKER = r"""
import glob, json, os, sys, time
import numpy as np
import jax
from render import _staging
from render._bench import compile_render, load_variant
path, model, scale, repeat, hold, out = sys.argv[1:7]
_staging.HOLD = hold == "1"
kw = {"sss_model": model} if model else {}
scene = load_variant(path, scale=float(scale), **kw)
key = jax.random.key(scene.settings.seed)
c0 = time.process_time()
c = compile_render(scene, key)
cpu = time.process_time() - c0
np.asarray(c(scene, key))
times = []
for _ in range(int(repeat)):
    t0 = time.perf_counter()
    img = np.asarray(c(scene, key))
    times.append(time.perf_counter() - t0)
np.save(out, img)
text = c.compiled.compiled.as_text()
print("RESULT " + json.dumps(dict(xla_s=c.compile_s, cpu_s=cpu, render_s=sorted(times)[len(times) // 2],
                                  hash_fusions=text.count("constant(2146121005)"),
                                  conditionals=text.count(" conditional("), fusions=text.count(" fusion("),
                                  size=f"{scene.camera.width}x{scene.camera.height}")))
"""


def ir_lines(dump: str) -> int:
    """Lines of LLVM IR (before optimisation) of the largest program in an XLA dump."""
    progs = sorted(glob.glob(os.path.join(dump, "*.cpu_after_optimizations.txt")), key=os.path.getsize)
    if not progs:
        return 0
    stem = progs[-1][: -len(".cpu_after_optimizations.txt")]
    n = 0
    for p in glob.glob(stem + ".part_*.ir-no-opt.ll") + glob.glob(stem + ".ir-no-opt.ll"):
        with open(p) as f:
            n += sum(1 for _ in f)
    return n


def measure(path: str, model: str, scale: float, repeat: int, hold: bool, npy: str) -> dict:
    with tempfile.TemporaryDirectory() as dump:
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
        env.update(PYTHONPATH=C.ROOT, XLA_FLAGS=f"--xla_dump_to={dump}", GLASSMILK_NO_CACHE="1")
        argv = [path, model, str(scale), str(repeat), "1" if hold else "0", npy]
        r = subprocess.run([sys.executable, "-c", WORKER, *argv], env=env, cwd=C.ROOT, capture_output=True, text=True)
        line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
        if r.returncode != 0 or line is None:
            raise SystemExit(f"{path} ({model or 'its model'}, hold={hold}) failed: exit {r.returncode}\n{r.stderr[-3000:]}")
        res = json.loads(line[len("RESULT "):])
        res["ir_lines"] = ir_lines(dump)
    return res


def main():
    p = C.parser(__doc__)
    p.add_argument("--scenes", nargs="*", help="scene names (default: " + " ".join(DEFAULT_CASES) + ")")
    p.add_argument("--case", action="append", default=[], help="SCENE[:MODEL], repeated (MODEL overrides sss_model)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--repeat", type=int, default=3, help="renders per measurement (median)")
    p.add_argument("--scale", type=float, default=0.125, help="camera resolution scale (default 1/8)")
    a = p.parse_args()
    import numpy as np

    cases = a.case or a.scenes or DEFAULT_CASES
    if a.quick:
        cases, a.rounds, a.repeat = cases[:1], 1, 1
    print(C.machine_line(), flush=True)
    results = {c: {True: [], False: []} for c in cases}
    diffs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rnd in range(a.rounds):
            for case in cases:
                name, _, model = case.partition(":")
                path = C.scene_paths([name])[0]
                order = (True, False) if rnd % 2 == 0 else (False, True)
                for hold in order:
                    r = measure(path, model, a.scale, a.repeat, hold, os.path.join(tmp, f"{hold}.npy"))
                    results[case][hold].append(r)
                    print(f"round {rnd + 1} {case} hold={hold}: XLA {r['xla_s']:.2f} s (cpu {r['cpu_s']:.2f} s), "
                          f"render {r['render_s']:.3f} s, IR {r['ir_lines']} lines", flush=True)
                d = float(np.max(np.abs(np.load(os.path.join(tmp, "True.npy")) - np.load(os.path.join(tmp, "False.npy")))))
                diffs[case] = max(diffs.get(case, 0.0), d)
    med = lambda rs, k: statistics.median(r[k] for r in rs)
    rows = []
    for case in cases:
        h, n = results[case][True], results[case][False]
        rows.append([case, h[0]["size"], f"{n[0]['ir_lines']} / {h[0]['ir_lines']}",
                     f"{n[0]['fusions']} / {h[0]['fusions']}", f"{n[0]['conditionals']} / {h[0]['conditionals']}",
                     f"{n[0]['hash_fusions']} / {h[0]['hash_fusions']}",
                     f"{med(n, 'xla_s'):.2f} / {med(h, 'xla_s'):.2f} s", f"{med(h, 'xla_s') / med(n, 'xla_s'):.2f}",
                     f"{med(n, 'cpu_s'):.2f} / {med(h, 'cpu_s'):.2f} s", f"{med(h, 'cpu_s') / med(n, 'cpu_s'):.2f}",
                     f"{med(n, 'render_s'):.3f} / {med(h, 'render_s'):.3f} s", f"{med(h, 'render_s') / med(n, 'render_s'):.2f}",
                     f"{diffs[case]:.3g}"])
    head = ["case", "size", "IR lines plain / held", "fusions", "conditionals", "hash fusions", "XLA compile",
            "held/plain", "CPU trace+compile", "held/plain", "render", "held/plain", "max abs diff"]
    text = f"{C.machine_line()}; {a.rounds} rounds, medians\n\n" + C.table(head, rows)
    print("\n" + text)
    C.write_text("held_values.md", text)
    C.write_json("held_values.json", {c: {str(k): v for k, v in r.items()} for c, r in results.items()})


if __name__ == "__main__":
    main()
