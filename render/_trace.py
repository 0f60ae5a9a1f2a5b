"""The ray tree of one camera ray, for debugging (`glassmilk trace`, the seed's Figure 4).

One ray is followed surface by surface in plain Python. Every step is the integrator's own
`_integrator.interact` (jitted once per scene structure), so the tree shows exactly what
the renderer does at each surface: which shape is hit, whether its surface is a true
interface (and the indices n1 -> n2 on both sides, from the priority rules of `_media`),
is passed through (it lies inside a higher-priority solid), or is opaque; the Fresnel R
and T there, total internal reflection, and the weights of the children. Unlike the
renderer's ``branching="random"`` paths, BOTH children of every Fresnel choice are
followed (the full ray tree, as ``branching="tree"``) up to the scene's max_depth;
branches whose throughput falls below ``threshold`` are pruned (and counted).

The result is a flat list of `Segment`s with parent ids (segment 0 is the camera ray), so
tests can check it and `format_tree` / `plot_tree` can show it.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _media
from ._camera import camera_ray
from ._geometry import inside_media, layout, nearest_hit
from ._integrator import Path, interact, pixel_jitter
from ._sampling import seed_from_key
from ._scene import SHAPE_KINDS, RenderSettings, Scene, _replace_static

PARTS = {"sphere": ("surface",), "plane": ("surface",), "cylinder": ("side", "bottom cap", "top cap")}

# how a segment was born from its parent's interaction
BIRTHS = ("camera", "reflect", "refract", "pass", "mirror")
# what happens where a segment ends
EVENTS = (
    "interface",  # a true dielectric interface: reflect (R) and refract (T) children
    "translucent",  # a translucent surface seen from outside: reflect (R), BSSRDF (T)
    "pass-through",  # the surface lies inside a higher-priority solid: straight on, weight 1
    "opaque",  # diffuse: next-event estimation, the path ends
    "mirror",  # a mirror bounce (weight = reflectance)
    "light",  # a sphere light (its radiance is added)
    "escape",  # leaves the scene (the environment radiance is added, if any)
)


@dataclasses.dataclass
class Segment:
    """One straight piece of the ray tree, from `origin` to where it meets the scene.

    Weights and throughputs are RGB (3,). `weight` is this segment's branch weight from its
    parent's interaction (F_r for a reflection, F_t = 1 - F_r for a refraction, 1 for a
    pass-through, the reflectance for a mirror); `throughput` is the product of every
    weight and every Beer-Lambert attenuation from the camera to this segment's origin,
    `arrival` the same at its end (after this segment's own attenuation).
    The interface fields (n1, n2, cos_i, R, T, tir, entering) describe the surface at the
    END of the segment; they are None where the event has none (light, escape).
    """

    id: int
    parent: int  # -1 for the camera ray
    birth: str  # one of BIRTHS
    depth: int  # specular scattering events before this segment (as the renderer counts)
    origin: np.ndarray
    direction: np.ndarray
    end: Optional[np.ndarray]  # None when the ray escapes
    t: float  # length (inf when it escapes)
    weight: np.ndarray
    throughput: np.ndarray
    arrival: np.ndarray
    event: str  # one of EVENTS
    slot: int = -1  # shape slot hit (-1 none); lights are reported in `light`
    shape: int = -1  # index of the shape in the scene file's [[shapes]] list
    kind: str = ""  # sphere / plane / cylinder
    part: str = ""  # side / bottom cap / top cap / surface
    material: str = ""
    mtype: str = ""
    priority: int = 0
    light: int = -1  # index among the sphere lights, for event "light"
    entering: Optional[bool] = None  # the ray goes into the shape's solid
    n1: Optional[float] = None
    n2: Optional[float] = None
    cos_i: Optional[float] = None
    R: Optional[float] = None
    T: Optional[float] = None
    tir: bool = False
    medium: str = ""  # the medium this segment travels through ("outside" or a material name)
    children: list = dataclasses.field(default_factory=list)
    notes: list = dataclasses.field(default_factory=list)  # pruned branches, depth limit, ...


@eqx.filter_jit
def _step(scene: Scene, path: Path):
    """One interaction of `interact`, plus what the tree shows about it."""
    table = _media.media_table(scene)
    it = interact(scene, table, path)
    lay = layout(scene.structure)
    slot = it.ev.slot
    s = jnp.clip(slot, 0, max(lay.n_slots - 1, 0))
    med = jnp.asarray(lay.medium)[s] if lay.n_slots else jnp.asarray(-1, jnp.int32)
    med = jnp.where((slot >= 0) & (slot < lay.n_slots), med, -1)
    iface = _media.is_interface(table, path.inside, med)
    n1, _ = _media.current(table, path.inside)
    n2, _ = _media.current(table, _media.toggled(path.inside, med))
    cos_dn = -jnp.sum(it.ev.n * path.d)  # > 0 where the ray enters the solid
    # which medium the ray travels through: the highest-priority solid containing it
    if lay.n_media:
        pr = jnp.where(path.inside, table.priority, jnp.iinfo(jnp.int32).min)
        cur = jnp.where(jnp.any(path.inside), jnp.argmax(pr), -1)
    else:
        cur = jnp.asarray(-1)
    hit_t = nearest_hit(scene, path.o, path.d, path.last, path.inward).t
    return it, iface, n1, n2, cos_dn, cur, hit_t


def _part_of(scene: Scene, slot: int, p: np.ndarray, n: np.ndarray) -> str:
    lay = layout(scene.structure)
    kind = SHAPE_KINDS[int(lay.kind[slot])]
    if kind != "cylinder":
        return "surface"
    axis = np.asarray(scene.cylinders.axis[int(lay.kind_index[slot])], np.float64)
    c = float(np.dot(n, axis))
    return "top cap" if c > 0.5 else "bottom cap" if c < -0.5 else "side"


def _media_names(scene: Scene) -> list[str]:
    """The material name of each medium solid, in media order."""
    lay = layout(scene.structure)
    return [scene.structure.shapes[int(lay.file_index[int(s)])].material for s in lay.media]


def camera_sample_ray(scene: Scene, x: int, y: int, sample: Optional[int] = None):
    """(origin, unit direction) of the camera ray through pixel (x, y) (x column, y row,
    (0, 0) top-left): through the pixel centre, or, with `sample`, exactly the renderer's
    sample number `sample` of that pixel (same sampler, seed and jitter)."""
    cam = scene.camera
    if not (0 <= x < cam.width and 0 <= y < cam.height):
        raise ValueError(f"pixel ({x}, {y}) is outside the {cam.width}x{cam.height} image "
                         f"(x must be in 0..{cam.width - 1}, y in 0..{cam.height - 1})")
    if sample is not None and not 0 <= sample < scene.settings.spp:
        spp = scene.settings.spp
        raise ValueError(f"sample {sample} is out of range: the scene has spp {spp} (samples 0..{spp - 1})")
    d = _camera_direction(scene, jnp.asarray(x, jnp.uint32), jnp.asarray(y, jnp.uint32),
                          jnp.asarray(0 if sample is None else sample, jnp.uint32), sample is not None)
    return np.asarray(cam.eye), np.asarray(d)


@eqx.filter_jit
def _camera_direction(scene: Scene, x, y, sample, jitter: bool):
    cam = scene.camera
    dt = scene.dtype
    if jitter:
        seed = seed_from_key(jax.random.key(scene.settings.seed))
        jx, jy = pixel_jitter(scene, seed, y * cam.width + x, sample)
    else:
        jx = jy = jnp.asarray(0.5, dt)
    return camera_ray(cam, y.astype(dt), x.astype(dt), jx, jy)


@eqx.filter_jit
def _start(scene: Scene, o, d):
    """The root path of the ray o + t d: unit direction, the media around o."""
    dt = scene.dtype
    d = d / jnp.linalg.norm(d)
    return Path(o, d, jnp.ones(3, dt), inside_media(scene, o), jnp.asarray(-1, jnp.int32), jnp.asarray(False),
                jnp.asarray(0, jnp.int32), jnp.asarray(True), jnp.zeros(3, dt))


def trace_ray(scene: Scene, origin, direction, *, threshold: float = 1e-3, max_segments: int = 10000) -> list[Segment]:
    """The ray tree of the ray origin + t direction (direction is normalised). The media
    around `origin` are found from the scene (`inside_media`), as for the camera.

    Both children of every Fresnel choice are followed up to the scene's max_depth;
    a child whose throughput (max over channels) is below `threshold` is pruned and
    noted on its parent. Returns the segments, segment 0 first, parents before children.
    """
    # `interact` reads only max_depth from the settings: keep the others at their defaults
    # so that changing spp, seed, ... does not compile `_step` again
    scene = _replace_static(scene, settings=RenderSettings(max_depth=scene.settings.max_depth))
    dt = scene.dtype
    lay = layout(scene.structure)
    S = lay.n_slots
    media = _media_names(scene)
    root = _start(scene, jnp.asarray(origin, dt), jnp.asarray(direction, dt))
    segs: list[Segment] = []
    queue = [(root, -1, "camera", np.ones(3))]
    while queue:
        if len(segs) >= max_segments:
            segs[-1].notes.append(f"stopped: more than {max_segments} segments")
            break
        path, parent, birth, weight = queue.pop(0)
        it, iface, n1, n2, cos_dn, cur, hit_t = _step(scene, path)
        slot = int(it.ev.slot)
        thr0 = np.asarray(path.thr, np.float64)
        arrival = np.asarray(it.ev.w, np.float64)
        seg = Segment(id=len(segs), parent=parent, birth=birth, depth=int(path.depth),
                      origin=np.asarray(path.o, np.float64), direction=np.asarray(path.d, np.float64),
                      end=None, t=float("inf"), weight=np.asarray(weight, np.float64), throughput=thr0,
                      arrival=arrival, event="escape",
                      medium="outside" if int(cur) < 0 else media[int(cur)])
        if parent >= 0:
            segs[parent].children.append(seg.id)
        segs.append(seg)
        if slot < 0:
            seg.arrival = thr0
            continue
        if slot >= S:  # interact leaves light hits at t = 0: take the distance itself
            seg.t = float(hit_t)
            seg.end = seg.origin + seg.t * seg.direction
            seg.event, seg.light = "light", slot - S
            continue
        p = np.asarray(it.ev.p, np.float64)
        seg.end = p
        seg.t = float(np.linalg.norm(p - seg.origin))
        info = scene.structure.shapes[int(lay.file_index[slot])]
        n = np.asarray(it.ev.n, np.float64)
        seg.slot, seg.shape, seg.kind = slot, int(lay.file_index[slot]), info.kind
        seg.part, seg.material, seg.mtype, seg.priority = _part_of(scene, slot, p, n), info.material, info.mtype, info.priority
        seg.entering = bool(cos_dn > 0)
        seg.cos_i = float(abs(cos_dn))
        mtype = info.mtype
        children = []  # (child path, birth, weight)
        if lay.medium[slot] >= 0 and not bool(iface):
            seg.event = "pass-through"
            seg.n1 = seg.n2 = float(n1)
            seg.R, seg.T = 0.0, 1.0
            children.append((it.r, "pass", np.ones(3)))
        elif mtype == "diffuse":
            seg.event = "opaque"
        elif mtype == "mirror":
            seg.event = "mirror"
            rho = np.asarray(it.r.thr, np.float64) / np.where(arrival > 0, arrival, 1.0)
            children.append((it.r, "mirror", rho))
        else:  # dielectric, or translucent (from outside: BSSRDF; from inside: dielectric)
            R = float(it.R)
            seg.event = "translucent" if bool(it.ev_translucent) else "interface"
            seg.n1, seg.n2 = float(n1), float(n2)
            seg.R, seg.T = R, 1.0 - R
            seg.tir = seg.event == "interface" and R >= 1.0
            children.append((it.r, "reflect", np.full(3, R)))
            if seg.event == "interface" and not seg.tir:
                children.append((it.t, "refract", np.full(3, 1.0 - R)))
            if seg.event == "translucent":
                seg.notes.append(f"T = {1 - R:.4g} enters the BSSRDF (diffusion + single scattering): "
                                 f"throughput {_fmt_rgb(arrival * (1 - R))}")
        for child, cbirth, w in children:
            cthr = np.asarray(child.thr, np.float64)
            if not bool(child.alive):
                seg.notes.append(f"{cbirth} branch not followed: max_depth {scene.settings.max_depth} reached")
            elif np.max(cthr) < threshold:
                seg.notes.append(f"{cbirth} branch pruned: throughput {_fmt_rgb(cthr)} < {threshold:g}")
            else:
                queue.append((child._replace(L=jnp.zeros(3, dt)), seg.id, cbirth, w))
    return segs


def trace_pixel(scene: Scene, x: int, y: int, sample: Optional[int] = None, *, threshold: float = 1e-3,
                max_segments: int = 10000) -> list[Segment]:
    """The ray tree of the camera ray through pixel (x, y); see `camera_sample_ray`."""
    o, d = camera_sample_ray(scene, x, y, sample)
    return trace_ray(scene, o, d, threshold=threshold, max_segments=max_segments)


# -- text -------------------------------------------------------------------------------
def _fmt_v(v) -> str:
    v = np.asarray(v, np.float64)
    tiny = 1e-6 * max(1.0, float(np.max(np.abs(v))))  # float noise around zero prints as 0
    return "(" + ", ".join(f"{0.0 if abs(c) < tiny else c:.4g}" for c in v) + ")"


def _fmt_rgb(v) -> str:
    v = np.asarray(v, np.float64)
    if np.allclose(v, v[0], rtol=1e-6, atol=0):
        return f"{v[0]:.4g}"
    return "[" + ", ".join(f"{c:.4g}" for c in v) + "]"


def describe(seg: Segment, scene: Optional[Scene] = None) -> list[str]:
    """The lines that `format_tree` prints for one segment (without indentation)."""
    head = f"#{seg.id} {seg.birth}" + (f" of #{seg.parent}" if seg.parent >= 0 else "")
    head += f"  depth {seg.depth}  in {seg.medium}  weight {_fmt_rgb(seg.weight)}  throughput {_fmt_rgb(seg.throughput)}"
    if seg.end is None:
        where = f"from {_fmt_v(seg.origin)} along {_fmt_v(seg.direction)} -> escapes"
        if scene is not None:
            where += " (environment radiance)" if scene.has_environment else " (no environment light: black)"
        return [head, where]
    where = f"from {_fmt_v(seg.origin)} to {_fmt_v(seg.end)}  t {seg.t:.4g}"
    if not np.allclose(seg.arrival, seg.throughput):
        where += f"  (arrives with {_fmt_rgb(seg.arrival)})"
    lines = [head, where]
    if seg.event == "light":
        lines.append(f"sphere light {seg.light}: its radiance is added")
        return lines
    shape = f"shape {seg.shape} {seg.kind} '{seg.material}' ({seg.mtype}, priority {seg.priority}) {seg.part}"
    side = "entering" if seg.entering else "leaving"
    if seg.event == "pass-through":
        lines.append(f"{shape}: pass-through ({side}; inside a higher-priority solid, index stays {seg.n1:.4g})")
    elif seg.event == "opaque":
        lines.append(f"{shape}: opaque (next-event estimation to the lights; the path ends)")
    elif seg.event == "mirror":
        lines.append(f"{shape}: mirror reflection")
    else:
        tir = "TIR" if seg.tir else "no TIR"
        lines.append(f"{shape}: interface {seg.n1:.4g} -> {seg.n2:.4g} ({side}, cos {seg.cos_i:.4f})  "
                     f"R {seg.R:.4f}  T {seg.T:.4f}  {tir}")
    return lines + list(seg.notes)


def format_tree(segs: list[Segment], scene: Optional[Scene] = None) -> str:
    """The tree as indented text, children under their parent."""
    out = []

    def walk(i, level):
        lines = describe(segs[i], scene)
        pad = "  " * level
        out.append(pad + lines[0])
        out.extend(pad + "   " + line for line in lines[1:])
        for c in segs[i].children:
            walk(c, level + 1)

    if segs:
        walk(0, 0)
    return "\n".join(out)


# -- plot -------------------------------------------------------------------------------
def projection_basis(scene: Scene, segs: list[Segment]):
    """(origin, e1, e2): the plane through the camera ray spanned by its direction (e1)
    and the camera's up vector made orthogonal to it (e2)."""
    o = segs[0].origin
    e1 = segs[0].direction / np.linalg.norm(segs[0].direction)
    up = np.asarray(scene.camera.up, np.float64)
    e2 = up - np.dot(up, e1) * e1
    if np.linalg.norm(e2) < 1e-9:
        e2 = np.cross(e1, [1.0, 0.0, 0.0])
    e2 /= np.linalg.norm(e2)
    return o, e1, e2


def _sections(scene: Scene, pts: np.ndarray) -> np.ndarray:
    """(S, N): a field per shape slot that is negative inside its solid and positive
    outside (a signed distance for spheres and planes, a box-like bound for capped
    cylinders), so that its zero contour is the solid's outline."""
    lay = layout(scene.structure)
    out = []
    for slot in range(lay.n_slots):
        kind, k = SHAPE_KINDS[int(lay.kind[slot])], int(lay.kind_index[slot])
        if kind == "sphere":
            c, r = np.asarray(scene.spheres.center[k], float), float(scene.spheres.radius[k])
            out.append(np.linalg.norm(pts - c, axis=1) - r)
        elif kind == "plane":
            q, n = np.asarray(scene.planes.point[k], float), np.asarray(scene.planes.normal[k], float)
            out.append((pts - q) @ n)
        else:
            cy = scene.cylinders
            b, a = np.asarray(cy.base[k], float), np.asarray(cy.axis[k], float)
            r, h = float(cy.radius[k]), float(cy.height[k])
            rel = pts - b
            z = rel @ a
            radial = np.linalg.norm(rel - z[:, None] * a, axis=1)
            out.append(np.maximum(radial - r, np.maximum(-z, z - h)))
    return np.array(out).reshape(lay.n_slots, len(pts))


def _extent(scene: Scene, proj, pts: np.ndarray):
    """Plot limits: the tree's points, grown to hold the bounded shapes near it."""
    view = float(np.linalg.norm(np.asarray(scene.camera.look_at, float) - np.asarray(scene.camera.eye, float)))
    pts = np.concatenate([pts, [proj(scene.camera.look_at)]])  # a tree that escapes at once still has a scale
    lo, hi = pts.min(0), pts.max(0)
    span = max(float(np.max(hi - lo)), 0.25 * view, 1e-6)
    lay = layout(scene.structure)
    boxes = []
    for slot in range(lay.n_slots):
        kind, k = SHAPE_KINDS[int(lay.kind[slot])], int(lay.kind_index[slot])
        if kind == "sphere":
            c, r = proj(scene.spheres.center[k]), float(scene.spheres.radius[k])
            boxes.append((c - r, c + r))
        elif kind == "cylinder":
            cy = scene.cylinders
            b = np.asarray(cy.base[k], float)
            ends = np.array([proj(b), proj(b + float(cy.height[k]) * np.asarray(cy.axis[k], float))])
            r = float(cy.radius[k])
            boxes.append((ends.min(0) - r, ends.max(0) + r))
    for blo, bhi in boxes:  # only shapes that come near the tree, and not far beyond it
        if np.all(bhi >= lo - span) and np.all(blo <= hi + span):
            lo, hi = np.minimum(lo, np.maximum(blo, lo - span)), np.maximum(hi, np.minimum(bhi, hi + span))
    span = max(float(np.max(hi - lo)), 1e-6)
    return lo - 0.08 * span, hi + 0.08 * span, span


def plot_tree(scene: Scene, segs: list[Segment], path: str, *, title: str = "") -> None:
    """Draw the tree over the cross-section of the scene in the projection plane (see
    `projection_basis`): shape outlines are the exact sections of each solid by the plane
    (contours of its inside test), segments are projected and coloured by throughput."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm

    o, e1, e2 = projection_basis(scene, segs)

    def proj(p):
        q = np.asarray(p, np.float64) - o
        return np.array([np.dot(q, e1), np.dot(q, e2)])

    ends = [proj(s.end) for s in segs if s.end is not None] + [proj(s.origin) for s in segs]
    lo, hi, span = _extent(scene, proj, np.array(ends))
    escape_len = 0.3 * span

    fig, ax = plt.subplots(figsize=(9, 7))
    # shape sections
    n = 500
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    world = o[None, :] + gx.reshape(-1, 1) * e1[None, :] + gy.reshape(-1, 1) * e2[None, :]
    fields = _sections(scene, world)
    lay = layout(scene.structure)
    cmap_shapes = plt.get_cmap("tab10")
    handles = []
    for slot in range(lay.n_slots):
        m = fields[slot].reshape(n, n)
        if not (m.min() < 0 < m.max()):
            continue
        info = scene.structure.shapes[int(lay.file_index[slot])]
        col = cmap_shapes(int(lay.file_index[slot]) % 10)
        ax.contour(gx, gy, m, levels=[0.0], colors=[col], linewidths=1.2)
        handles.append(plt.Line2D([], [], color=col, label=f"shape {int(lay.file_index[slot])}: {info.kind} '{info.material}'"))
    # segments
    lines, values, styles = [], [], []
    for s in segs:
        a = proj(s.origin)
        b = proj(s.end) if s.end is not None else a + escape_len * proj(s.origin + s.direction) - escape_len * proj(s.origin)
        lines.append([a, b])
        values.append(max(float(np.max(s.throughput)), 1e-12))
        styles.append("dashed" if s.end is None else "solid")
    vmin = min(min(values), 0.999)
    norm = LogNorm(vmin=vmin, vmax=1.0)
    lc = LineCollection(lines, cmap="viridis", norm=norm, linestyles=styles,
                        linewidths=[0.8 + 2.2 * max(0.0, 1 + np.log10(v) / 3) for v in values])
    lc.set_array(np.asarray(values))
    ax.add_collection(lc)
    fig.colorbar(lc, ax=ax, shrink=0.8, label="throughput (max over RGB)")
    for s in segs:
        if s.end is not None and s.event in ("opaque", "translucent", "light"):
            b = proj(s.end)
            ax.plot(*b, marker={"opaque": "s", "translucent": "o", "light": "*"}[s.event], color="k", ms=5)
    ax.plot(*proj(segs[0].origin), marker="^", color="r", ms=8)
    handles.append(plt.Line2D([], [], color="r", marker="^", ls="", label="camera"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("along the camera ray")
    ax.set_ylabel("up (orthogonal to the ray)")
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_title(title or f"ray tree: {len(segs)} segments (dashed: escapes)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
