"""Shared helpers of the benchmark scripts: paths, argument parsing, tables, plots,
the cache of converged renders, and a one-line description of the machine."""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import platform
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "benchmarks", "out")  # git-ignored: caches and raw results
DOCS = os.path.join(ROOT, "docs")
SCENES_DIR = os.path.join(ROOT, "examples", "scenes")

if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def scene_paths(names=None) -> list[str]:
    """examples/scenes/*.toml, or the named ones (stem or path)."""
    every = sorted(glob.glob(os.path.join(SCENES_DIR, "*.toml")))
    if not names:
        return every
    out = []
    for n in names:
        p = n if n.endswith(".toml") else os.path.join(SCENES_DIR, f"{n}.toml")
        if not os.path.exists(p):
            raise SystemExit(f"no scene {n!r}; have: {', '.join(stem(e) for e in every)}")
        out.append(p)
    return out


def stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.strip().splitlines()[0], epilog=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a fast smoke run: smaller images, fewer samples and cases")
    p.add_argument("--no-plots", action="store_true", help="print the tables only")
    return p


def machine_line() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        model = platform.processor()
    load = ""
    if hasattr(os, "getloadavg"):
        load = f", load average {os.getloadavg()[0]:.1f} at the start"
    import jax

    return (f"{os.cpu_count()}-core CPU ({model}), JAX {jax.__version__} {jax.default_backend()} backend"
            f" with {jax.device_count()} device(s){load}")


def table(headers: list[str], rows: list[list]) -> str:
    """A Markdown pipe table (also readable in a terminal)."""
    cells = [[str(h) for h in headers]] + [[_fmt(v) for v in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(cells[0], widths)) + " |",
             "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |" for r in cells[1:]]
    return "\n".join(lines)


def _fmt(v) -> str:
    if isinstance(v, float):
        if v != v:
            return "-"
        a = abs(v)
        if a == 0:
            return "0"
        if a >= 1e5 or a < 1e-3:
            return f"{v:.3g}"
        if a >= 100:
            return f"{v:.0f}"
        if a >= 10:
            return f"{v:.1f}"
        return f"{v:.3g}"
    return str(v)


def fmt_time(s: float) -> str:
    if s != s:
        return "-"
    if s == float("inf"):
        return "never"
    if s < 1:
        return f"{s * 1e3:.0f} ms"
    if s < 120:
        return f"{s:.1f} s"
    if s < 7200:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.1f} h"


def renderer_hash() -> str:
    """A hash of the renderer's source (render/, dipole/): cached converged renders are
    recomputed whenever it changes."""
    h = hashlib.sha1()
    for pkg in ("render", "dipole"):
        for path in sorted(glob.glob(os.path.join(ROOT, pkg, "**", "*"), recursive=True)):
            if os.path.isfile(path) and path.endswith((".py", ".toml")) and "/_bench" not in path and "/_cli" not in path:
                h.update(os.path.relpath(path, ROOT).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    return h.hexdigest()[:12]


def out_path(name: str) -> str:
    os.makedirs(OUT, exist_ok=True)
    return os.path.join(OUT, name)


def write_json(name: str, obj) -> str:
    path = out_path(name)
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, default=float)
    return path


def write_text(name: str, text: str) -> str:
    path = out_path(name)
    with open(path, "w") as f:
        f.write(text)
    return path


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def tidy(fig, top: float = 0.93) -> None:
    """No minor tick labels on log axes (they collide on short ranges); no overlaps."""
    from matplotlib.ticker import NullFormatter

    for ax in fig.axes:
        if ax.get_xscale() == "log":
            ax.xaxis.set_minor_formatter(NullFormatter())
        if ax.get_yscale() == "log":
            ax.yaxis.set_minor_formatter(NullFormatter())
    fig.tight_layout(rect=(0, 0, 1, top))


def save_fig(fig, name: str, quick: bool) -> str:
    """docs/NAME.png (benchmarks/out/quick_NAME.png for --quick runs, so that a smoke run
    never overwrites the published plots)."""
    tidy(fig)
    path = out_path(f"quick_{name}.png") if quick else os.path.join(DOCS, f"{name}.png")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


class Clock:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


# One measurement of compile_time.py and xla_options.py: a fresh process of some tree of
# this repository (PYTHONPATH) that loads a scene at a camera scale, compiles its render
# ahead of time (render._bench.compile_render: trace+lower, then XLA, never from a cache),
# renders it once apart (page faults of the new program) and `repeat` times more, saves the
# last image and prints a RESULT line. It uses only what every revision since the
# compile-time benchmark has (`render._bench`). argv: scene scale repeat devices npy
# [XLA option under test: the render's own COMPILER_OPTIONS that it sets itself are dropped].
RENDER_WORKER = r"""
import json, sys, time
import numpy as np
import jax
from render import _integrator
from render._bench import compile_render, load_variant
path, scale, repeat, devices, out = sys.argv[1:6]
option = sys.argv[6] if len(sys.argv) > 6 else ""
scale, repeat, devices = float(scale), int(repeat), int(devices)
for opts in getattr(_integrator, "COMPILER_OPTIONS", {}).values():
    for name in [n for n in opts if "--" + n + "=" in option]:
        del opts[name]
scene = load_variant(path, scale=scale)
key = jax.random.key(scene.settings.seed)
c0, w0 = time.process_time(), time.perf_counter()
c = compile_render(scene, key, devices=devices)
cw, cc = time.perf_counter() - w0, time.process_time() - c0
np.asarray(c(scene, key))
times = []
for _ in range(repeat):
    t0 = time.perf_counter()
    img = np.asarray(c(scene, key))
    times.append(time.perf_counter() - t0)
np.save(out, img)
print("RESULT " + json.dumps(dict(compile_s=cw, compile_cpu_s=cc, lower_s=c.lower_s, xla_s=c.compile_s,
                                  render_s=sorted(times)[len(times) // 2], size=f"{scene.camera.width}x{scene.camera.height}")))
"""


def render_worker(tree: str, scene: str, scale: float, repeat: int, devices: int, npy: str, env: dict,
                  option: str = "") -> tuple[dict | None, str]:
    """Run RENDER_WORKER with PYTHONPATH=tree: (its RESULT, or None if it failed; the
    last lines of its stderr)."""
    import subprocess

    env = dict(env, PYTHONPATH=tree)
    argv = [scene, str(scale), str(repeat), str(devices), npy] + ([option] if option else [])
    r = subprocess.run([sys.executable, "-c", RENDER_WORKER, *argv], env=env, cwd=tree, capture_output=True, text=True)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if r.returncode != 0 or line is None:
        return None, f"exit {r.returncode}: " + r.stderr[-3000:]
    return json.loads(line[len("RESULT "):]), ""


def computations(hlo: str) -> dict[str, list[str]]:
    """The computations of an optimised HLO module's text (the entry, loop bodies,
    branches, fused computations): name -> instruction lines."""
    import re

    comps, cur = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m:
            cur = comps.setdefault(m.group(1), [])
        elif line.startswith("}"):
            cur = None
        elif cur is not None and "=" in line:
            cur.append(line)
    return comps


def loop_bodies(hlo: str) -> dict[str, list[str]]:
    """The while-loop bodies of an optimised HLO module's text: name -> instruction lines."""
    import re

    comps = computations(hlo)
    return {name: comps[name] for name in set(re.findall(r"body=%?([\w.\-]+)", hlo)) & set(comps)}
