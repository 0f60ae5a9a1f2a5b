"""Shared helpers of the optional Mitsuba 3 cross-checks (benchmarks/mitsuba.py,
benchmarks/mitsuba_walk.py): finding a libLLVM recent enough for drjit, importing the
real `mitsuba` package (not benchmarks/mitsuba.py, whose folder is first on sys.path),
whether its LLVM variant starts here, and running one side of a comparison in a child
process."""

from __future__ import annotations

import glob
import json
import os
import re
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def import_mitsuba():
    """The real mitsuba package, not benchmarks/mitsuba.py."""
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != HERE]
    try:
        import mitsuba
    finally:
        sys.path[:] = saved
    return mitsuba


def find_libllvm() -> str | None:
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        return env
    cands = []
    for pat in ("/usr/lib/x86_64-linux-gnu/libLLVM.so.*", "/usr/lib/x86_64-linux-gnu/libLLVM-*.so",
                "/usr/lib/llvm-*/lib/libLLVM.so*", "/usr/lib/llvm-*/lib/libLLVM-*.so*",
                "/usr/local/opt/llvm/lib/libLLVM.dylib"):
        cands += glob.glob(pat)

    def version(p):
        m = re.search(r"(?:llvm-|LLVM[.-]so\.|LLVM-)(\d+)", p)
        return int(m.group(1)) if m else 0

    cands = sorted(set(cands), key=version, reverse=True)
    return cands[0] if cands else None


def start_llvm_variant():
    """Set DRJIT_LIBLLVM_PATH, select `llvm_ad_rgb`; return (drjit, mitsuba)."""
    lib = find_libllvm()
    if lib:
        os.environ["DRJIT_LIBLLVM_PATH"] = lib
    import drjit as dr

    mi = import_mitsuba()
    mi.set_variant("llvm_ad_rgb")
    return dr, mi


def usable() -> str | None:
    """None if mitsuba's LLVM variant works here, else the reason it does not."""
    try:
        import_mitsuba()
    except ImportError:
        return "mitsuba is not installed (pip install -e '.[validate]' adds it)"
    lib = find_libllvm()
    env = dict(os.environ)
    if lib:
        env["DRJIT_LIBLLVM_PATH"] = lib
    code = "import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); import drjit as dr; print(dr.llvm.Float([1, 2]) * 2)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False, cwd="/")
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["?"])[-1]
        return (f"mitsuba's llvm_ad_rgb variant does not start (libLLVM: {lib or 'none found'}; on Debian 12 "
                f"'apt-get install libllvm19', or set DRJIT_LIBLLVM_PATH): {tail}")
    return None


def in_subprocess(script: str, kind: str, spec: dict, env: dict | None = None) -> dict:
    """Run ``python SCRIPT --child KIND SPEC`` and return the JSON of its last line."""
    cmd = [sys.executable, os.path.abspath(script), "--child", kind, json.dumps(spec)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{kind} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def child_env(devices: int) -> dict:
    """The environment of a child process of ours on `devices` host devices (XLA_FLAGS
    set for it alone; no compilation cache: compile times are measured)."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def sensor(mi, cam: dict, width: int, height: int, spp: int) -> dict:
    """Mitsuba's sensor for our [camera] table: perspective, vertical fov, a box pixel
    filter (a KxK block average is then a render at 1/K resolution), float32 RGB, its
    independent sampler."""
    T = mi.ScalarTransform4f
    return {"type": "perspective", "fov": float(cam["fov"]), "fov_axis": "y",
            "to_world": T().look_at(origin=cam["eye"], target=cam["look_at"], up=cam["up"]),
            "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"},
                     "pixel_format": "rgb", "component_format": "float32"},
            "sampler": {"type": "independent", "sample_count": spp}}


def time_renders(dr, mi, scene, spp: int, repeat: int):
    """(the first render's seconds: Mitsuba JIT-compiles its kernels there; the seconds
    of `repeat` more, seeds 1, 2, ...; the last image as a numpy array)."""
    import time

    import numpy as np

    def one(seed):
        t = time.perf_counter()
        img = mi.render(scene, spp=spp, seed=seed)
        dr.eval(img)
        dr.sync_thread()
        return time.perf_counter() - t, img

    first, _ = one(0)
    times, img = [], None
    for i in range(repeat):
        t, img = one(1 + i)
        times.append(t)
    return first, times, np.array(img, dtype=np.float32)


def parse_args(doc: str, argv, script: str, more=None):
    """The command line of a cross-check: --quick, --rounds (alternate the renderers this
    many times), --old (also time ours at another revision), and what `more(parser)`
    adds. None, after saying why, where Mitsuba's LLVM variant does not start here."""
    import _common as C

    p = C.parser(doc)
    p.add_argument("--rounds", type=int, default=2, help="alternate the renderers this many times (default 2)")
    p.add_argument("--old", default=None, help="also time ours from this git revision or directory, e.g. the "
                                               "previous main, in the same run")
    if more:
        more(p)
    args = p.parse_args(argv)
    why = usable()
    if why:
        print(f"benchmarks/{script}: skipped: {why}")
        return None
    return args
