"""Where a render's CPU time goes, by kind of code: the compiled program's kernels, XLA's
CPU runtime around them (the thunk executor: one call per kernel, copy or loop), the
thread pool's workers looking for work, libc (copies, allocation), Python.

    python benchmarks/cpu_profile.py                                  # milk_sphere, random walk, both cores
    python benchmarks/cpu_profile.py --scene glass_sphere --sss-model none --devices 1
    python benchmarks/cpu_profile.py --resolution 96x96 --spp 4 --seconds 3 --top 5

Needs Linux `perf` (`perf record` allowed for this user). A child process loads the scene
(`render._bench.load_variant`; `--sss-model` overrides its translucent materials' model,
"none" keeps the file's), compiles the render ahead of time on `--devices` CPU devices
(`compile_render`, with the render's compiler options) and renders it once; then
`perf record -F 1999 -g -p PID -- sleep SECONDS` samples it while it renders again and
again (execution only: no tracing or compilation in the samples). Each sample is classed
by its innermost symbol: "kernels" (code that XLA compiled, which perf sees through the
JIT's map or not at all), "XLA runtime" (the thunk executor and the rest of `xla::`,
`tsl::` and Eigen in jaxlib),
"pool: looking for work" (Eigen's thread pool stealing and polling its queues), "libc"
(memmove, malloc, free), "Python" and "other". The table gives each class's share of all
samples and of the samples that are not the pool looking for work (the work itself), and
the samples per thread; `--top N` lists each class's N most sampled symbols.
"""

from __future__ import annotations

import collections
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)

CHILD = r"""
import os, sys, time
import jax
from render._bench import compile_render, load_variant
path, model, res, spp, dev, ready = sys.argv[1:7]
kw = {} if model == "none" else {"sss_model": model}
w, h = (int(v) for v in res.split("x"))
sc = load_variant(path, width=w, height=h, spp=int(spp), **kw)
key = jax.random.key(sc.settings.seed)
c = compile_render(sc, key, devices=int(dev))
c(sc, key)
open(ready, "w").write("1")
n, t0 = 0, time.perf_counter()
while not os.path.exists(ready + ".stop"):
    c(sc, key)
    n += 1
print("RENDER", (time.perf_counter() - t0) / max(n, 1), n)
"""

CLASSES = [
    ("pool: looking for work", re.compile(r"GlobalSteal|PopBack|MaybeGetTask|WorkerLoop|Task::operator=|RunQueue")),
    ("XLA runtime", re.compile(r"xla::|tsl::|Eigen::")),
    ("libc", re.compile(r"libc\.so|ld-linux")),
    ("Python", re.compile(r"libpython")),
    ("kernels", re.compile(r"perf-\d+\.map|\[unknown\] \(\[JIT\]|\[JIT\]")),
]


def classify(line: str) -> str:
    for name, pat in CLASSES:
        if pat.search(line):
            return name
    return "other"


def main():
    p = C.parser(__doc__)
    p.add_argument("--scene", default="milk_sphere")
    p.add_argument("--sss-model", default="random_walk", help='translucent model, or "none" for the file\'s')
    p.add_argument("--resolution", default="192x192")
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--devices", type=int, default=2)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--top", type=int, default=0, help="list each class's N most sampled symbols")
    a = p.parse_args()
    if a.quick:
        a.resolution, a.seconds = "24x24", 0.5
    if shutil.which("perf") is None:
        raise SystemExit("cpu_profile.py: `perf` is not installed (Debian: apt install linux-perf)")
    scene = C.scene_paths([a.scene])[0]
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    if a.devices > 1:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={a.devices}".strip()
        os.environ["XLA_FLAGS"] = env["XLA_FLAGS"]  # so that the machine line counts the child's devices
    print(C.machine_line())
    with tempfile.TemporaryDirectory() as tmp:
        ready, data = os.path.join(tmp, "ready"), os.path.join(tmp, "perf.data")
        child = subprocess.Popen([sys.executable, "-c", CHILD, scene, a.sss_model, a.resolution, str(a.spp),
                                  str(a.devices), ready], cwd=C.ROOT, env=env, stdout=subprocess.PIPE, text=True)
        while not os.path.exists(ready):
            if child.poll() is not None:
                raise SystemExit(f"cpu_profile.py: the render process ended (status {child.returncode})")
            time.sleep(0.2)
        rec = subprocess.run(["perf", "record", "-F", "1999", "-g", "-p", str(child.pid), "-o", data, "--",
                              "sleep", str(a.seconds)], capture_output=True, text=True)
        open(ready + ".stop", "w").write("1")
        out, _ = child.communicate()
        if rec.returncode != 0:
            raise SystemExit(f"cpu_profile.py: perf record failed: {rec.stderr.strip()[-300:]}")
        per_render, renders = next((float(s.split()[1]), int(s.split()[2])) for s in out.splitlines() if s.startswith("RENDER"))
        script = subprocess.run(["perf", "script", "-i", data, "-F", "tid,ip,sym,dso", "-G"], capture_output=True, text=True)
    counts, threads, symbols = collections.Counter(), collections.Counter(), collections.Counter()
    for line in script.stdout.splitlines():
        head = line.split()
        if len(head) < 2 or not head[0].isdigit():
            continue  # a call chain's inner frames: only each sample's first line counts
        kind = classify(line)
        counts[kind] += 1
        threads[head[0]] += 1
        sym = re.sub(r"^\s*\d+\s+[0-9a-f]+\s+", "", line)
        symbols[(kind, re.sub(r"\s*\(.*\)$", "", sym)[:90])] += 1
    total = sum(counts.values())
    work = total - counts["pool: looking for work"]
    if not total:
        raise SystemExit("cpu_profile.py: perf recorded no samples")
    rows = [[k, counts[k], f"{100 * counts[k] / total:.1f} %",
             "-" if k == "pool: looking for work" else f"{100 * counts[k] / max(work, 1):.1f} %"]
            for k in [c for c, _ in CLASSES] + ["other"]]
    print(f"{C.stem(scene)} ({a.sss_model}), {a.resolution}, {a.spp} spp, {a.devices} device(s): {renders} renders "
          f"sampled, {per_render:.3f} s each; {total} samples over {a.seconds:g} s")
    print(C.table(["class", "samples", "of all", "of the work"], rows))
    print("samples per thread: " + ", ".join(f"{n}" for _, n in threads.most_common()))
    for k in ([c for c, _ in CLASSES] + ["other"]) if a.top else []:
        top = sorted(((n, s) for (c, s), n in symbols.items() if c == k), reverse=True)[:a.top]
        if top:
            print(f"{k}: " + "; ".join(f"{s} {100 * n / total:.1f} %" for n, s in top))


if __name__ == "__main__":
    main()
