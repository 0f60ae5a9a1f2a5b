"""The size of each scene's render program, two revisions side by side: the jaxpr's
equations (what tracing and lowering walk), lines of LLVM IR before LLVM's optimisation
and XLA fusions in the compiled program (what XLA and LLVM compile). Unlike compile time
these are the same in every run, whatever the machine's load.

    python benchmarks/program_size.py --old c6cbc6a                 # that revision against this tree
    python benchmarks/program_size.py --old REV_OR_DIR --new REV_OR_DIR --scenes milk_sphere

`--old` / `--new` as in benchmarks/compile_time.py (a git revision, exported with `git
archive`, or a directory; defaults `main` and this tree). Each measurement is a fresh
process of that tree: it loads the scene with its own [render] settings, the camera at
`--scale` of its size in each direction (default 1/8), counts the equations of
`jax.make_jaxpr` of the render (nested jaxprs included), then compiles it on one device
with XLA's dump (`--xla_dump_to`, a temporary directory) and counts the IR lines of the
render's modules and the fusions of its optimised HLO.

The table (markdown) goes to stdout and benchmarks/out/program_size.md.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile

import _common as C  # noqa: E402  (puts the repository root on sys.path)
from compile_time import tree_of  # noqa: E402

WORKER = r"""
import glob, os, sys
tree, path, scale, dump = sys.argv[1:5]
sys.path.insert(0, tree)
import jax
from render._bench import compile_render, load_variant
from render._integrator import render
scene = load_variant(path, scale=float(scale))
key = jax.random.key(scene.settings.seed)
n = 0
def walk(j):
    global n
    for e in j.eqns:
        n += 1
        for p in e.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    walk(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    walk(sub)
walk(jax.make_jaxpr(lambda sc, k: render(sc, k))(scene, key).jaxpr)
jax.clear_caches()
compile_render(scene, key)
ir = sum(sum(1 for _ in open(f)) for f in glob.glob(os.path.join(dump, "*jit__lambda*ir-no-opt.ll")))
hlo = glob.glob(os.path.join(dump, "*jit__lambda.cpu_after_optimizations.txt"))[0]
print("RESULT", n, ir, open(hlo).read().count(" fusion("))
"""


def measure(tree: str, scene: str, scale: float) -> tuple[int, int, int]:
    with tempfile.TemporaryDirectory() as dump:
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
        env["XLA_FLAGS"] = f"--xla_dump_to={dump}"
        out = subprocess.run([sys.executable, "-c", WORKER, tree, scene, str(scale), dump],
                             capture_output=True, text=True, env=env, cwd=tree)
        line = [s for s in out.stdout.splitlines() if s.startswith("RESULT")]
        if not line:
            raise SystemExit(f"{C.stem(scene)} with {tree} failed:\n{out.stderr[-2000:]}")
        return tuple(int(v) for v in line[0].split()[1:])


def main():
    p = C.parser(__doc__)
    p.add_argument("--old", default="main", help="git revision or directory (default main)")
    p.add_argument("--new", default=None, help="git revision or directory (default this tree)")
    p.add_argument("--scenes", nargs="*", default=["glass_sphere", "milk_sphere", "glass_of_milk"])
    p.add_argument("--scale", type=float, default=0.125)
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old, new = tree_of(a.old, tmp, "old"), tree_of(a.new, tmp, "new")
        rows = []
        for scene in C.scene_paths(a.scenes):
            o, n = measure(old, scene, a.scale), measure(new, scene, a.scale)
            rows.append([C.stem(scene)] + [f"{x} -> {y} ({y / x:.2f})" for x, y in zip(o, n)])
            print(rows[-1], flush=True)
    text = (f"old: {a.old}, new: {a.new or 'this tree'}; camera at {a.scale} of each scene's size\n\n"
            + C.table(["scene", "jaxpr equations", "LLVM IR lines", "fusions"], rows))
    print(text)
    C.write_text("program_size.md", text)


if __name__ == "__main__":
    main()
