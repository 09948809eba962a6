"""Triangle meshes of one epoch of the city and the Embree ray caster.

Meshes are built from ``trimesh`` primitives (unit box, 8-sided cylinder, icosphere of 80 faces, a
gable prism) instanced with numpy (scale → rotate about z → translate), plus a terrain heightfield on a
4 m grid extending 60 m beyond the city. All triangles of an epoch go into one ``embreex`` scene
(``EmbreeScene.run(origins, directions, dists, output=1)`` called directly, about 5× faster than
trimesh's ray wrapper).

Per triangle we keep a material: ASPRS class (2 ground, 5 vegetation, 6 building, 1 other), a
reflectance in [0, 1] (used for intensity) and a ``crown`` flag. Tree crowns are *partly transparent*:
each time a ray hits a crown surface it stops there with probability ``stop_prob`` (default 0.45),
otherwise it continues from just past the hit point (up to ``layers`` surfaces). This gives first
returns on leaves with last returns below them (ALS) and partial occlusion by trees (ground).
Coordinates are float32 in the city frame (metres, origin at the SW corner).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from synth.city.layout import EPOCH_CODES, CityPlan

CLASS_GROUND, CLASS_VEG, CLASS_BUILDING, CLASS_OTHER = 2, 5, 6, 1


def _templates() -> dict[str, np.ndarray]:
    """Unit primitives as ``(T, 3, 3)`` triangle arrays, base at z = 0 (crown centred at 0)."""
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation((0, 0, 0.5))
    cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=8)
    cyl.apply_translation((0, 0, 0.5))
    ico = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    # gable prism over a unit footprint, ridge along x at height 1
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0], [-0.5, 0, 1], [0.5, 0, 1]])
    f = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [1, 2, 5], [3, 0, 4]])
    gable = trimesh.Trimesh(vertices=v, faces=f, process=False)
    return {k: np.asarray(m.triangles, dtype=np.float64) for k, m in
            {"box": box, "cyl": cyl, "ico": ico, "gable": gable}.items()}


def _instance(tpl: np.ndarray, scale: np.ndarray, ang: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Instances of template ``(T,3,3)``: scale ``(N,3)``, yaw ``(N,)`` rad, translation ``(N,3)`` → ``(N*T,3,3)``."""
    if len(scale) == 0:
        return np.zeros((0, 3, 3))
    p = tpl[None] * scale[:, None, None, :]
    c, s = np.cos(ang)[:, None, None], np.sin(ang)[:, None, None]
    x = c * p[..., 0] - s * p[..., 1]
    y = s * p[..., 0] + c * p[..., 1]
    out = np.stack([x, y, p[..., 2]], axis=-1) + trans[:, None, None, :]
    return out.reshape(-1, 3, 3)


@dataclass
class Scene:
    """All triangles of one epoch with per-triangle material."""

    triangles: np.ndarray  # (T, 3, 3) float32, city frame metres
    cls: np.ndarray  # (T,) uint8 ASPRS class
    refl: np.ndarray  # (T,) float32 reflectance
    crown: np.ndarray  # (T,) bool, partly transparent


class _SceneParts:
    """Accumulates triangle batches ``(T, 3, 3)`` with class, reflectance and crown flag, in order."""

    def __init__(self) -> None:
        self.tris: list[np.ndarray] = []
        self.cls: list[np.ndarray] = []
        self.refl: list[np.ndarray] = []
        self.crown: list[np.ndarray] = []

    def add(self, t: np.ndarray, c: int, r: float | np.ndarray, is_crown: bool = False) -> None:
        """Append triangles ``t`` (T, 3, 3) of ASPRS class ``c`` with reflectance ``r`` (scalar or (T,))."""
        self.tris.append(t)
        self.cls.append(np.full(len(t), c, np.uint8))
        self.refl.append(np.broadcast_to(np.asarray(r, np.float32), (len(t),)).astype(np.float32))
        self.crown.append(np.full(len(t), is_crown))

    def scene(self) -> Scene:
        """All batches concatenated into one :class:`Scene`."""
        return Scene(triangles=np.concatenate(self.tris).astype(np.float32), cls=np.concatenate(self.cls),
                     refl=np.concatenate(self.refl), crown=np.concatenate(self.crown))


def build_scene(plan: CityPlan, epoch: str, *, terrain_step_m: float = 4.0, margin_m: float = 60.0,
                crown_scale: float = 1.0) -> Scene:
    """Mesh the plan for ``epoch`` (``"als"`` or ``"ground"``): objects of that epoch and of both.

    ``crown_scale`` scales every tree crown's radii (seasonal change: < 1 for a leaf-off epoch).
    Overhang slabs (``plan.slabs``) belong to their building and share its base height and epoch.
    """
    keep_code = EPOCH_CODES[epoch]
    tpl = _templates()
    out = _SceneParts()
    _add_terrain(out, plan, terrain_step_m, margin_m)
    _add_buildings(out, plan, tpl, keep_code)
    _add_trees(out, plan, tpl, keep_code, crown_scale)
    _add_boxes(out, plan, tpl, keep_code)
    po = plan.poles
    if po["x"].size:
        x, y = po["x"], po["y"]
        out.add(_instance(tpl["cyl"], np.stack([po["r"], po["r"], po["h"] + 0.3], 1), np.zeros_like(x),
                          np.stack([x, y, plan.terrain.height(x, y) - 0.3], 1)), CLASS_OTHER, 0.4)
    return out.scene()


def _add_terrain(out: _SceneParts, plan: CityPlan, step_m: float, margin_m: float) -> None:
    """Terrain heightfield on a ``step_m`` grid reaching ``margin_m`` beyond the city (metres)."""
    g = np.arange(-margin_m, plan.size_m + margin_m + 1e-9, step_m)
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z = plan.terrain.height(X, Y)
    P = np.stack([X, Y, Z], axis=-1)
    a, b, c, d = P[:-1, :-1], P[1:, :-1], P[1:, 1:], P[:-1, 1:]
    terr = np.concatenate([np.stack([a, b, c], axis=-2).reshape(-1, 3, 3),
                           np.stack([a, c, d], axis=-2).reshape(-1, 3, 3)])
    out.add(terr, CLASS_GROUND, 0.3)


def _add_slabs(out: _SceneParts, plan: CityPlan, tpl: dict[str, np.ndarray], base_of: dict[float, float]) -> None:
    """Overhang slabs of the buildings in ``base_of`` (building id -> base height, metres)."""
    sl = plan.slabs
    if not sl or sl["bid"].size == 0:
        return
    m = np.isin(sl["bid"], list(base_of))
    if not np.any(m):
        return
    z0 = np.array([base_of[b] for b in sl["bid"][m].tolist()]) + sl["z"][m]
    out.add(_instance(tpl["box"], np.stack([sl["lx"][m], sl["ly"][m], sl["lz"][m]], 1), sl["ang"][m],
                      np.stack([sl["cx"][m], sl["cy"][m], z0], 1)), CLASS_BUILDING, 0.3)


def _add_buildings(out: _SceneParts, plan: CityPlan, tpl: dict[str, np.ndarray], keep_code: int) -> None:
    """Walls, gable roofs and overhang slabs of the building parts of epoch ``keep_code`` or both."""
    p = plan.parts
    sel = (p["epoch"] == 0) | (p["epoch"] == keep_code)
    if not np.any(sel):
        return
    cx, cy, lx, ly, ang = p["cx"][sel], p["cy"][sel], p["lx"][sel], p["ly"][sel], p["ang"][sel]
    # a building's parts share one base height and eave height
    bids = p["bid"][sel]
    zc = plan.terrain.height(cx, cy)
    base = np.zeros_like(zc)
    for u in np.unique(bids):
        m = bids == u
        base[m] = zc[m].min()
    h = p["h"][sel]
    walls = _instance(tpl["box"], np.stack([lx, ly, h + 1.5], 1), ang, np.stack([cx, cy, base - 1.5], 1))
    out.add(walls, CLASS_BUILDING, 0.35)
    g_ = p["roof"][sel] > 0
    if np.any(g_):
        along = lx[g_] >= ly[g_]
        sx = np.where(along, lx[g_], ly[g_])
        sy = np.where(along, ly[g_], lx[g_])
        gang = ang[g_] + np.where(along, 0.0, math.pi / 2)
        roofs = _instance(tpl["gable"], np.stack([sx, sy, p["ridge"][sel][g_]], 1), gang,
                          np.stack([cx[g_], cy[g_], base[g_] + h[g_]], 1))
        out.add(roofs, CLASS_BUILDING, 0.2)
    _add_slabs(out, plan, tpl, dict(zip(bids.tolist(), base.tolist(), strict=True)))


def _add_trees(out: _SceneParts, plan: CityPlan, tpl: dict[str, np.ndarray], keep_code: int,
               crown_scale: float) -> None:
    """Trunks and crowns (radii × ``crown_scale``) of the trees of epoch ``keep_code`` or both."""
    t = plan.trees
    sel = (t["epoch"] == 0) | (t["epoch"] == keep_code)
    if not np.any(sel):
        return
    x, y = t["x"][sel], t["y"][sel]
    z = plan.terrain.height(x, y)
    th, tr, rx, rz = t["trunk_h"][sel], t["trunk_r"][sel], t["crown_rx"][sel], t["crown_rz"][sel]
    if crown_scale != 1.0:
        rx, rz = rx * crown_scale, rz * crown_scale
    trunks = _instance(tpl["cyl"], np.stack([tr, tr, th + rz], 1), np.zeros_like(x), np.stack([x, y, z - 0.3], 1))
    out.add(trunks, CLASS_VEG, 0.45)
    ang = np.arange(len(x)) * 0.7
    crowns = _instance(tpl["ico"], np.stack([rx, rx * 0.9, rz], 1), ang, np.stack([x, y, z + th + rz], 1))
    out.add(crowns, CLASS_VEG, 0.55, is_crown=True)


def _add_boxes(out: _SceneParts, plan: CityPlan, tpl: dict[str, np.ndarray], keep_code: int) -> None:
    """Hedges, fences and cars (body + cabin) of epoch ``keep_code`` or both."""
    H = plan.terrain.height
    bx = plan.boxes
    sel = (bx["epoch"] == 0) | (bx["epoch"] == keep_code)
    for kind, cl, r in ((0, CLASS_VEG, 0.5), (1, CLASS_OTHER, 0.4)):
        m = sel & (bx["kind"] == kind)
        if np.any(m):
            x, y = bx["cx"][m], bx["cy"][m]
            out.add(_instance(tpl["box"], np.stack([bx["lx"][m], bx["ly"][m], bx["lz"][m] + 0.3], 1), bx["ang"][m],
                              np.stack([x, y, H(x, y) - 0.3], 1)), cl, r)
    m = sel & (bx["kind"] == 2)
    if np.any(m):
        x, y, hz, ang = bx["cx"][m], bx["cy"][m], bx["lz"][m], bx["ang"][m]
        z = H(x, y)
        body = _instance(tpl["box"], np.stack([bx["lx"][m], bx["ly"][m], 0.55 * hz], 1), ang,
                         np.stack([x, y, z + 0.25], 1))
        cabin = _instance(tpl["box"], np.stack([0.55 * bx["lx"][m], 0.9 * bx["ly"][m], 0.45 * hz - 0.25], 1), ang,
                          np.stack([x, y, z + 0.25 + 0.55 * hz], 1))
        out.add(body, CLASS_OTHER, 0.6)
        out.add(cabin, CLASS_OTHER, 0.6)


@dataclass
class Hits:
    """Result of :meth:`RayCaster.cast` for ``N`` rays (``-1`` primitive = no hit)."""

    first_t: np.ndarray  # (N,) float64 metres along the ray to the first surface hit
    first_prim: np.ndarray  # (N,) int64
    last_t: np.ndarray  # (N,) float64 metres to the surface where the ray stopped
    last_prim: np.ndarray  # (N,) int64
    last_normal: np.ndarray  # (N, 3) float32 geometric normal at the stop (unnormalised)


class RayCaster:
    """Embree ray casting over a :class:`Scene` with partly transparent crowns."""

    def __init__(self, scene: Scene, *, stop_prob: float = 0.45, layers: int = 6) -> None:
        from embreex import mesh_construction, rtcore_scene

        self.scene = scene
        self.stop_prob = stop_prob
        self.layers = layers
        self._embree = rtcore_scene.EmbreeScene()
        self._mesh = mesh_construction.TriangleMesh(self._embree, np.ascontiguousarray(scene.triangles))
        self.rays_cast = 0

    def cast(self, origins: np.ndarray, dirs: np.ndarray, rng: np.random.Generator,
             max_dist: float | None = None) -> Hits:
        """Cast ``(N,3)`` rays (unit ``dirs``) up to ``max_dist`` metres; crowns pass rays at random."""
        n = len(origins)
        o64 = np.asarray(origins, np.float64)
        d32 = np.ascontiguousarray(dirs, np.float32)
        first_t = np.full(n, np.inf)
        first_p = np.full(n, -1, np.int64)
        last_t = np.full(n, np.inf)
        last_p = np.full(n, -1, np.int64)
        normal = np.zeros((n, 3), np.float32)
        t_acc = np.zeros(n)
        active = np.arange(n)
        for it in range(self.layers):
            if active.size == 0:
                break
            org = np.ascontiguousarray((o64[active] + d32[active] * t_acc[active, None]).astype(np.float32))
            kw = {}
            if max_dist is not None:
                kw["dists"] = np.ascontiguousarray(np.maximum(max_dist - t_acc[active], 1e-3).astype(np.float32))
            res = self._embree.run(org, d32[active], output=1, **kw)
            self.rays_cast += active.size
            prim = res["primID"].astype(np.int64)
            hit = prim >= 0
            idx = active[hit]
            ph = prim[hit]
            tt = t_acc[idx] + res["tfar"][hit].astype(np.float64)
            unset = first_p[idx] < 0
            first_t[idx[unset]] = tt[unset]
            first_p[idx[unset]] = ph[unset]
            stop = (~self.scene.crown[ph]) | (rng.random(ph.size) < self.stop_prob) | (it == self.layers - 1)
            si = idx[stop]
            last_t[si] = tt[stop]
            last_p[si] = ph[stop]
            normal[si] = res["Ng"][hit][stop]
            active = idx[~stop]
            t_acc[active] = tt[~stop] + 1e-3
        return Hits(first_t, first_p, last_t, last_p, normal)

    def intensity(self, prim: np.ndarray, dirs: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Return strength in [0, 1]: reflectance × |cos incidence| (``prim`` must be ≥ 0)."""
        nn = np.linalg.norm(normal, axis=1) + 1e-12
        cos = np.abs(np.sum(normal * dirs, axis=1)) / nn
        return self.scene.refl[prim] * (0.3 + 0.7 * cos)
