"""Start-up of the command line: wall seconds of whole `glassmilk` processes.

    python benchmarks/startup.py                      # this tree, 3 repeats
    python benchmarks/startup.py --before /path/to/other/checkout --repeat 5
    python benchmarks/startup.py --before DIR --before-python DIR_VENV/bin/python

Measures, each as a fresh process (median of --repeat runs, interleaved):

* `glassmilk render glass_sphere -o out.png --spp 1`, first run on an empty cache (cold)
  and the run after it (warm: the compiled program comes from the program cache, or in
  older trees from JAX's persistent compilation cache after tracing);
* the same warm run writing `out.exr`;
* a bad scene file's one-line error (`fov = 400`; exit status 2);
* `glassmilk --help`.

With --before DIR the same commands run from another checkout too (its module
`glassmilk` if it has one, else the older `fit._cli`), in the same session, so the two
columns are comparable; a checkout without the cache compiles on both runs. Both run
with this Python (its installed packages) unless --before-python names another one (the
other checkout's own environment, e.g. with other versions of its dependencies). The
table goes to stdout.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import _common as C  # noqa: E402  (puts the repository root on sys.path)


def _module(tree: str) -> str:
    return "glassmilk" if os.path.exists(os.path.join(tree, "glassmilk", "__main__.py")) else "fit._cli"


def _run(tree: str, args: list[str], env_extra: dict, python: str | None = None) -> tuple[float, int]:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "GLASSMILK_NO_CACHE")}
    env["PYTHONPATH"] = tree
    env.update(env_extra)
    t0 = time.perf_counter()
    p = subprocess.run([python or sys.executable, "-m", _module(tree), *args], cwd=tree, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return time.perf_counter() - t0, p.returncode


KEYS = ("cold", "warm", "warm_exr", "bad", "help")


def measure(tree: str, repeat: int, work: str, python: str | None = None) -> dict[str, list[float]]:
    scene = os.path.join(tree, "examples", "scenes", "glass_sphere.toml")
    bad = os.path.join(work, "bad.toml")
    with open(scene) as f, open(bad, "w") as g:
        g.write(f.read().replace("fov = 40", "fov = 400"))
    out = os.path.join(work, "out.png")
    res: dict[str, list[float]] = {k: [] for k in KEYS}
    for i in range(repeat):
        cache = tempfile.mkdtemp(prefix="cache-", dir=work)  # empty: a cold start
        env = {"GLASSMILK_CACHE_DIR": cache}
        for key in ("cold", "warm"):
            t, rc = _run(tree, ["render", scene, "-o", out, "--spp", "1", "-q"], env, python)
            if rc != 0:
                raise SystemExit(f"{tree}: render exited {rc}")
            res[key].append(t)
        t, rc = _run(tree, ["render", scene, "-o", os.path.join(work, "out.exr"), "--spp", "1", "-q"], env, python)
        if rc != 0:
            raise SystemExit(f"{tree}: render exited {rc}")
        res["warm_exr"].append(t)
        t, rc = _run(tree, ["render", bad, "-o", out], env, python)
        if rc != 2:
            raise SystemExit(f"{tree}: the bad scene exited {rc}, expected 2")
        res["bad"].append(t)
        t, rc = _run(tree, ["--help"], env, python)
        res["help"].append(t)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--before", metavar="DIR", help="another checkout to measure in the same run")
    ap.add_argument("--before-python", metavar="PY", help="the Python that runs --before (default: this one)")
    args = ap.parse_args()
    trees = [("this tree", C.ROOT, None)]
    if args.before:
        trees.append(("before", os.path.abspath(args.before), args.before_python))
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    with tempfile.TemporaryDirectory() as work:
        results = {name: {k: [] for k in KEYS} for name, _, _ in trees}
        for _ in range(args.repeat):  # interleaved, so that the load of the machine hits both alike
            for name, tree, python in trees:
                for k, v in measure(tree, 1, work, python).items():
                    results[name][k] += v
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"glassmilk start-up, wall seconds (median of {args.repeat}; {os.cpu_count()} CPU cores, "
          f"load average {load0:.1f} at the start, {load:.1f} at the end)\n")
    cols = [name for name, _, _ in trees]
    print("| command | " + " | ".join(cols) + " |")
    print("|---|" + "---|" * len(cols))
    rows = (("cold", "`render glass_sphere --spp 1`, first run (empty cache)"),
            ("warm", "`render glass_sphere --spp 1`, second run"),
            ("warm_exr", "the same, writing an EXR"),
            ("bad", "bad scene file's error (exit 2)"),
            ("help", "`glassmilk --help`"))
    for key, label in rows:
        cells = []
        for name in cols:
            v = results[name][key]
            cells.append(f"{statistics.median(v):.2f} ({min(v):.2f}-{max(v):.2f})")
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
