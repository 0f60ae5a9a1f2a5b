"""The size of each scene's render program, two revisions side by side: the jaxpr's
equations (what tracing and lowering walk), lines of LLVM IR before LLVM's optimisation
and XLA fusions in the compiled program (what XLA and LLVM compile). Unlike compile time
these are the same in every run, whatever the machine's load. And how many of the
fusions' computing instructions are copies: XLA's CPU fusion puts a cheap producer into
every fusion that consumes it (the same instruction of the traced program, by opcode,
name and source frame, in two or more fusions), so each copy is compiled (and run) again.

    python benchmarks/program_size.py --old c6cbc6a                 # that revision against this tree
    python benchmarks/program_size.py --old REV_OR_DIR --new REV_OR_DIR --scenes milk_sphere
    python benchmarks/program_size.py --old . --scenes glass_of_milk --where 20    # where the copies come from

`--old` / `--new` as in benchmarks/compile_time.py (a git revision, exported with `git
archive`, or a directory; defaults `main` and this tree). Each measurement is a fresh
process of that tree: it loads the scene with its own [render] settings, the camera at
`--scale` of its size in each direction (default 1/8), counts the equations of
`jax.make_jaxpr` of the render (nested jaxprs included), then compiles it on one device
with XLA's dump (`--xla_dump_to`, a temporary directory) and counts the IR lines of the
render's modules and the fusions of its optimised HLO, and the computing instructions
of those fusions (not parameters, constants, bitcasts, broadcasts, reshapes, slices,
concatenates, iotas or converts, which index rather than compute), of them the copies.
`--where N` lists the N source lines of this project whose instructions are copied most
(the new tree's; innermost frame).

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
print("RESULT", n, ir, open(hlo).read().count(" fusion("), hlo)
"""

_INDEXING = {"parameter", "tuple", "get-tuple-element", "bitcast", "constant", "broadcast", "reshape", "slice",
             "concatenate", "iota", "convert"}


def _frames(hlo: str, tree: str) -> dict[int, str]:
    """Stack frame id -> 'file:line function' of its innermost frame in the checkout
    `tree` (the HLO text's FileNames, FunctionNames, FileLocations and StackFrames tables)."""
    import re

    tables = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}
    sec = None
    for line in hlo.splitlines():
        if line in tables:
            sec = line
            continue
        m = re.match(r"^(\d+) (.*)$", line) if sec else None
        if not m:
            sec = None
            continue
        tables[sec][int(m.group(1))] = m.group(2)
    files = {i: v.strip('"') for i, v in tables["FileNames"].items()}
    funcs = {i: v.strip('"') for i, v in tables["FunctionNames"].items()}
    locs = {}
    for i, v in tables["FileLocations"].items():
        m = re.search(r"file_name_id=(\d+) function_name_id=(\d+) line=(\d+)", v)
        locs[i] = (int(m.group(1)), int(m.group(2)), int(m.group(3)))
    parent = {}
    for i, v in tables["StackFrames"].items():
        m = re.search(r"file_location_id=(\d+) parent_frame_id=(\d+)", v)
        parent[i] = (int(m.group(1)), int(m.group(2)))
    roots = {os.path.abspath(tree).rstrip("/") + "/", os.path.realpath(tree).rstrip("/") + "/"}
    out = {}
    for fid in parent:
        f, seen = fid, set()
        while f in parent and f not in seen:
            seen.add(f)
            loc, up = parent[f]
            file, fn, line = locs[loc]
            name = files[file]
            root = next((r for r in roots if name.startswith(r)), None)
            if "site-packages" not in name and root:
                out[fid] = f"{name[len(root):]}:{line} {funcs[fn]}"
                break
            f = up
    return out


def copies(hlo: str, tree: str = C.ROOT) -> tuple[int, int, dict[str, int]]:
    """(computing instructions in the fusions of an optimised HLO module, how many of them
    are copies of one in another fusion, copies per source line of the checkout `tree`
    that traced it)."""
    import re
    from collections import Counter, defaultdict

    comps = C.computations(hlo)
    fusions = defaultdict(set)
    total = 0
    for c in set(re.findall(r"kind=k\w+, calls=%([\w.\-]+)", hlo)):
        for line in comps.get(c, []):
            m = re.search(r"=\s*\S+\s([a-z][\w\-]*)\(", line)
            if not m or m.group(1) in _INDEXING:
                continue
            sf = re.search(r"stack_frame_id=(\d+)", line)
            name = re.search(r'op_name="([^"]+)"', line)
            fusions[(m.group(1), int(sf.group(1)) if sf else -1, name.group(1) if name else "")].add(c)
            total += 1
    frames = _frames(hlo, tree)
    where = Counter()
    for (_, sf, _), cs in fusions.items():
        if len(cs) > 1:
            where[frames.get(sf, "?")] += len(cs) - 1
    return total, total - len(fusions), dict(where)


def measure(tree: str, scene: str, scale: float) -> tuple[tuple[int, ...], dict[str, int]]:
    with tempfile.TemporaryDirectory() as dump:
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
        env["XLA_FLAGS"] = f"--xla_dump_to={dump}"
        out = subprocess.run([sys.executable, "-c", WORKER, tree, scene, str(scale), dump],
                             capture_output=True, text=True, env=env, cwd=tree)
        line = [s for s in out.stdout.splitlines() if s.startswith("RESULT")]
        if not line:
            raise SystemExit(f"{C.stem(scene)} with {tree} failed:\n{out.stderr[-2000:]}")
        n, ir, fus, hlo = line[0].split()[1:5]
        total, dup, where = copies(open(hlo).read(), tree)
        return (int(n), int(ir), int(fus), total, dup), where


def main():
    p = C.parser(__doc__)
    p.add_argument("--old", default="main", help="git revision or directory (default main)")
    p.add_argument("--new", default=None, help="git revision or directory (default this tree)")
    p.add_argument("--scenes", nargs="*", default=["glass_sphere", "milk_sphere", "glass_of_milk"])
    p.add_argument("--scale", type=float, default=0.125)
    p.add_argument("--where", type=int, default=0, help="list the N source lines with the most copies")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old, new = tree_of(a.old, tmp, "old"), tree_of(a.new, tmp, "new")
        rows = []
        for scene in C.scene_paths(a.scenes):
            (o, _), (n, where) = measure(old, scene, a.scale), measure(new, scene, a.scale)
            rows.append([C.stem(scene)] + [f"{x} -> {y} ({y / x:.2f})" for x, y in zip(o, n)]
                        + [f"{o[4] / o[3]:.2f} -> {n[4] / n[3]:.2f}"])
            print(rows[-1], flush=True)
            if a.where:
                print(f"{C.stem(scene)}: copied instructions by source line (innermost frame of this project)")
                for k, v in sorted(where.items(), key=lambda kv: -kv[1])[:a.where]:
                    print(f"  {v:5d}  {k}")
    text = (f"old: {a.old}, new: {a.new or 'this tree'}; camera at {a.scale} of each scene's size\n\n"
            + C.table(["scene", "jaxpr equations", "LLVM IR lines", "fusions", "fused instructions", "of them copies",
                       "copies / fused"], rows))
    print(text)
    C.write_text("program_size.md", text)


if __name__ == "__main__":
    main()
