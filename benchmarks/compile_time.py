"""Compile time and render time per scene, two revisions of the renderer side by side.

    python benchmarks/compile_time.py                          # main against this tree
    python benchmarks/compile_time.py --old REV_OR_DIR --new REV_OR_DIR [--rounds 3]
    python benchmarks/compile_time.py --scenes milk_sphere glass_sphere --scale 0.25
    python benchmarks/compile_time.py --old . --new-flags=--xla_backend_optimization_level=0

`--old` / `--new` name a git revision of this repository (exported with `git archive`
to a temporary directory) or a directory holding a checkout (another worktree); the
defaults are `main` and this tree. `--old-flags` / `--new-flags` give one side extra
XLA_FLAGS (the same tree under two XLA settings: `--old . --new-flags=...`; otherwise
XLA_FLAGS is cleared for both). Every measurement is a fresh process with
PYTHONPATH set to that tree: it loads the scene with its own [render] settings (spp,
light_samples, sss_samples, ...), the camera scaled by `--scale` in each direction
(default 1/8: compile time does not depend on the resolution, render time does),
compiles the render ahead of time on one device (`render._bench.compile_render`:
trace+lower, then XLA, never from a compilation cache) and renders it once apart,
then `--repeat` times with the scene's seed (`_common.RENDER_WORKER`). Old and new alternate, scene by scene, for `--rounds`
rounds, so that both see the same machine load; the table gives medians over the
rounds of: compile wall seconds, compile CPU seconds of the process (all its threads;
steadier than wall time on a loaded machine), the median render wall time, and the
largest |new - old| over the pixels of the two images (0: the same image bit for bit).

The table (markdown) goes to stdout and benchmarks/out/compile_time.md, the raw
results to benchmarks/out/compile_time.json.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)



def tree_of(spec: str | None, tmp: str, label: str) -> str:
    """A directory holding the renderer of `spec` (a directory, or a git revision)."""
    if spec is None:
        return C.ROOT
    if os.path.isdir(spec):
        return os.path.abspath(spec)
    rev = subprocess.run(["git", "-C", C.ROOT, "rev-parse", "--verify", spec + "^{commit}"], capture_output=True, text=True)
    if rev.returncode != 0:
        raise SystemExit(f"--{label} {spec!r}: neither a directory nor a git revision of {C.ROOT}")
    out = os.path.join(tmp, label)
    os.makedirs(out)
    archive = subprocess.run(["git", "-C", C.ROOT, "archive", rev.stdout.strip()], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", out], input=archive.stdout, check=True)
    return out


def measure(tree: str, scene: str, scale: float, repeat: int, npy: str, flags: str = "") -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    if flags:
        env["XLA_FLAGS"] = flags
    res, err = C.render_worker(tree, scene, scale, repeat, 1, npy, env)
    if res is None:
        raise SystemExit(f"{scene} with {tree} failed ({err})")
    return res


def main():
    p = C.parser(__doc__)
    p.add_argument("--old", default="main", help="git revision or directory (default main)")
    p.add_argument("--new", default=None, help="git revision or directory (default this tree)")
    p.add_argument("--scenes", nargs="*", help="scene names or paths (default every examples/scenes file)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeat", type=int, default=3, help="renders per measurement (median)")
    p.add_argument("--scale", type=float, default=0.125, help="camera resolution scale (default 1/8)")
    p.add_argument("--old-flags", default="", help="XLA_FLAGS of the old side's processes (default none)")
    p.add_argument("--new-flags", default="", help="XLA_FLAGS of the new side's processes (default none)")
    a = p.parse_args()
    import numpy as np

    scenes = C.scene_paths(a.scenes)
    if a.quick:
        scenes, a.rounds, a.repeat = scenes[:1], 1, 1
    rows = {C.stem(s): {"old": [], "new": [], "diff": []} for s in scenes}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"old": tree_of(a.old, tmp, "old"), "new": tree_of(a.new, tmp, "new")}
        load0 = os.getloadavg()[0]
        t_start = time.time()
        for rnd in range(a.rounds):
            for s in scenes:
                imgs = {}
                order = ("old", "new") if rnd % 2 == 0 else ("new", "old")
                for which in order:
                    npy = os.path.join(tmp, f"{which}.npy")
                    res = measure(trees[which], s, a.scale, a.repeat, npy, getattr(a, which + "_flags"))
                    rows[C.stem(s)][which].append(res)
                    imgs[which] = np.load(npy)
                    print(f"round {rnd + 1} {C.stem(s)} {which}: compile {res['compile_s']:.2f} s "
                          f"(cpu {res['compile_cpu_s']:.2f} s), render {res['render_s']:.3f} s", file=sys.stderr, flush=True)
                d = float(np.max(np.abs(imgs["new"].astype(np.float64) - imgs["old"]))) if imgs["new"].shape == imgs["old"].shape else float("nan")
                rows[C.stem(s)]["diff"].append(d)
        load1 = os.getloadavg()[0]
    med = lambda rs, k: statistics.median(r[k] for r in rs)  # noqa: E731
    label = lambda name, flags: name + (f" (XLA_FLAGS {flags})" if flags else "")  # noqa: E731
    lines = [f"old: {label(a.old, a.old_flags)}, new: {label(a.new or 'this tree', a.new_flags)}; {a.rounds} rounds, medians; load average {load0:.1f} at the "
             f"start, {load1:.1f} at the end ({(time.time() - t_start) / 60:.1f} min); {C.machine_line()}", "",
             "| scene | size | compile old | compile new | new/old | compile CPU old | compile CPU new | new/old "
             "| render old | render new | new/old | max abs(new - old) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        co, cn = med(r["old"], "compile_s"), med(r["new"], "compile_s")
        po, pn = med(r["old"], "compile_cpu_s"), med(r["new"], "compile_cpu_s")
        ro, rn = med(r["old"], "render_s"), med(r["new"], "render_s")
        lines.append(f"| {name} | {r['new'][0]['size']} | {co:.1f} s | {cn:.1f} s | {cn / co:.2f} | {po:.1f} s | {pn:.1f} s "
                     f"| {pn / po:.2f} | {ro:.3f} s | {rn:.3f} s | {rn / ro:.2f} | {max(r['diff']):.3g} |")
    table = "\n".join(lines)
    print(table)
    os.makedirs(C.OUT, exist_ok=True)
    with open(os.path.join(C.OUT, "compile_time.md"), "w") as f:
        f.write(table + "\n")
    with open(os.path.join(C.OUT, "compile_time.json"), "w") as f:
        json.dump({"old": a.old, "new": a.new, "old_flags": a.old_flags, "new_flags": a.new_flags, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
