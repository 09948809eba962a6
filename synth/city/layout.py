"""Procedural city plan: terrain, districts, street grids, buildings, vegetation, street furniture, walks.

Everything here is plain geometry in the *city frame*: metres, origin at the city's SW corner, x east,
y north, z up (terrain height, a few metres of rolling relief). Nothing is meshed here
(:mod:`synth.city.scene` does that); the plan is a deterministic function of ``(seed, params)``.

Plan, in order:

- **Terrain**: a sum of a few long-wavelength sinusoids (300–1200 m, total relief ~4–8 m) plus small
  bumps (60–120 m, ~0.3 m). :meth:`Terrain.height` is analytic; the mesh samples it on a grid.
- **Districts**: the city is split into an ``n × n`` grid of districts (~350 m each). Each has its own
  street-grid orientation (−45°…45°), block size (50–110 m), street half-width and a type:
  ``downtown`` (centre; 15–80 m, flat roofs, courtyards/U/L footprints), ``mixed`` (6–25 m, flat or
  pitched) or ``residential`` (4–11 m houses, gable roofs, hedges, fences, garden trees). Block corners
  must lie inside the district shrunk by a margin (blocks cut by the district edge become open land
  with scattered trees; 8 % of blocks are parks); the margins between districts are arterials lined
  with trees. A district too small for 2 blocks (tiny test cities) gets an unrotated, finer grid.
- **Cross-section of a street** (distances from the centreline): carriageway to ``hw``; parked cars
  centred at ``hw − 1.1``; trees and poles at ``hw + 0.7``; walking path at ``hw + 2.0``; block edge at
  ``hw + 3.5`` (hedges/fences just inside it).
- **Walks** (trajectories ``traj0..``): along sidewalks of one district's grid, turning at intersections
  at random, resampled later by arc length.
- **Temporal change** between the ALS epoch and the ground epoch (defaults; the amounts are
  :class:`synth.city.config.Difficulty` options): ~20 % of cars near walks only in ALS, ~20 %
  moved (new position only in ground), one building (nearest the middle of ``traj0``) only in ground,
  ~15 % of trees near walks only in ALS; optionally more new buildings, demolished buildings
  (``building_removed``, ALS only) and cars parked in empty slots (``car_added``, ground only).
  Every object carries ``epoch`` in ``{"both", "als", "ground"}``.
- **Difficulty extras** (off by default): terrain relief, the share of parks and open squares
  (no buildings, no street trees) and overhang slabs (canopies over the sidewalk, balconies), see
  :mod:`synth.city.config`. Extras draw from their own seeded streams, so that with them off
  the plan is the historical one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from synth.city.config import Difficulty

SIDEWALK_M = 3.5
"""Distance from the curb (carriageway edge) to the block edge, metres."""
PATH_OFFSET_M = 2.0
"""Walking path distance from the curb, metres."""
FURNITURE_OFFSET_M = 0.7
"""Trees and poles distance from the curb, metres."""


@dataclass
class Terrain:
    """Rolling analytic terrain ``z = h(x, y)`` in metres (city frame)."""

    kx: np.ndarray
    ky: np.ndarray
    amp: np.ndarray
    phase: np.ndarray
    river: tuple[float, float, float, float, float, float] | None = None  # cx cy nx ny half_width depth (m)

    @classmethod
    def random(cls, rng: np.random.Generator, relief_m: float = 6.0) -> Terrain:
        n_big, n_small = 4, 6
        lam = np.concatenate([rng.uniform(300, 1200, n_big), rng.uniform(60, 120, n_small)])
        amp = np.concatenate([rng.uniform(0.5, 1.0, n_big) * relief_m / (2 * n_big) * 2,
                              rng.uniform(0.1, 0.3, n_small) / 2])
        th = rng.uniform(0, 2 * np.pi, lam.size)
        return cls(kx=2 * np.pi * np.cos(th) / lam, ky=2 * np.pi * np.sin(th) / lam, amp=amp,
                   phase=rng.uniform(0, 2 * np.pi, lam.size))

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Terrain height (metres) at city-frame ``x, y`` (any broadcastable shapes)."""
        x = np.asarray(x, dtype=np.float64)[..., None]
        y = np.asarray(y, dtype=np.float64)[..., None]
        z = np.sum(self.amp * np.sin(self.kx * x + self.ky * y + self.phase), axis=-1)
        if self.river is None:
            return z
        cx, cy, nx, ny, hw, depth = self.river
        dist = np.abs(nx * (x[..., 0] - cx) + ny * (y[..., 0] - cy))
        return z - depth * np.clip(1.0 - (dist / hw) ** 2, 0.0, 1.0)

    def river_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Horizontal distance (m) from points to the river's centre line (``inf`` without a river)."""
        if self.river is None:
            return np.full(np.shape(x), np.inf)
        cx, cy, nx, ny, _, _ = self.river
        return np.abs(nx * (np.asarray(x) - cx) + ny * (np.asarray(y) - cy))


@dataclass
class District:
    """One district: an axis-aligned rectangle with its own rotated street grid."""

    x0: float
    y0: float
    x1: float
    y1: float
    angle: float  # radians, street-grid orientation
    sx: float  # block pitch along local u, metres
    sy: float  # block pitch along local v, metres
    hw: float  # carriageway half-width, metres
    kind: str  # "downtown" | "mixed" | "residential"
    ou: float = 0.0  # grid offset along u
    ov: float = 0.0
    blocks: set[tuple[int, int]] = field(default_factory=set)  # (k, m) of built blocks
    lot_w: float | None = None  # suburban style: fixed lot width, metres
    house: tuple[float, float, float, float] | None = None  # suburban: footprint fractions, height, ridge
    tilt_deg: float = 0.0  # irregular style: buildings rotated by up to ±tilt_deg against the street

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    def to_world(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """District-grid ``(u, v)`` (metres) → city-frame ``(x, y)``."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        cx, cy = self.center
        return cx + c * np.asarray(u) - s * np.asarray(v), cy + s * np.asarray(u) + c * np.asarray(v)

    def inside(self, x: np.ndarray, y: np.ndarray, margin: float) -> np.ndarray:
        return ((x > self.x0 + margin) & (x < self.x1 - margin)
                & (y > self.y0 + margin) & (y < self.y1 - margin))

    def grid_u(self, k: np.ndarray) -> np.ndarray:
        return self.ou + np.asarray(k) * self.sx

    def grid_v(self, k: np.ndarray) -> np.ndarray:
        return self.ov + np.asarray(k) * self.sy


@dataclass
class CityPlan:
    """The full plan. Object tables are dicts of equal-length numpy arrays (city frame, metres)."""

    size_m: float
    terrain: Terrain
    districts: list[District]
    parts: dict[str, np.ndarray]  # building parts: cx cy lx ly ang h roof(0 flat/1 gable) ridge bid epoch
    trees: dict[str, np.ndarray]  # x y trunk_h trunk_r crown_rx crown_rz epoch
    boxes: dict[str, np.ndarray]  # hedges/fences/cars: cx cy cz lx ly lz ang kind(0 hedge,1 fence,2 car) epoch
    poles: dict[str, np.ndarray]  # x y h r
    walks: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (K, 2) polyline vertices
    changes: list[dict] = field(default_factory=list)
    slabs: dict[str, np.ndarray] = field(default_factory=dict)  # overhangs: cx cy z lx ly lz ang bid
    free_slots: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # empty parking (x, y, ang)


EPOCH_CODES = {"both": 0, "als": 1, "ground": 2}
_STREET_TREE_P = {"downtown": 0.4, "industrial": 0.15}
"""Probability of a street tree every 8–15 m by district kind (others 0.75)."""


def _apply_style(districts: list[District], style: str, rng: np.random.Generator) -> None:
    """Adjust the districts for a town ``style`` (see :data:`synth.city.config.STYLES`); ``mixed`` is a no-op.

    ``grid``: one unrotated street grid across the city; ``irregular``: uneven block pitches and
    buildings turned by up to ±20° against the street; ``suburban``: residential everywhere, each
    district one house model on equal lots; ``industrial``: large low sheds on big blocks, few trees.
    ``parks``, ``river`` and ``hills`` change the park share, the terrain and its clearing elsewhere.
    """
    if style == "grid":
        d0 = districts[0]
        for d in districts:
            d.angle, d.sx, d.sy, d.hw = 0.0, d0.sx, d0.sy, d0.hw
            d.ou, d.ov = d0.ou + (d0.x0 + d0.x1 - d.x0 - d.x1) / 2, d0.ov + (d0.y0 + d0.y1 - d.y0 - d.y1) / 2
    elif style == "irregular":
        for d in districts:
            d.sx, d.sy, d.tilt_deg = d.sx * rng.uniform(0.6, 1.5), d.sy * rng.uniform(0.6, 1.5), 20.0
    elif style == "suburban":
        for d in districts:
            d.kind, d.sx, d.sy = "residential", rng.uniform(90, 130), rng.uniform(45, 55)
            d.lot_w = rng.uniform(15, 20)
            d.house = (rng.uniform(0.6, 0.8), rng.uniform(0.6, 0.8), rng.uniform(5, 7), rng.uniform(0.3, 0.4))
    elif style == "industrial":
        for d in districts:
            d.kind, d.sx, d.sy = "industrial", rng.uniform(110, 170), rng.uniform(90, 140)


def _random_river(rng: np.random.Generator, size_m: float) -> tuple[float, float, float, float, float, float]:
    """A straight river across the city: centre, unit normal, half-width 20–35 m, depth 2–3.5 m."""
    th = rng.uniform(0, np.pi)
    c = rng.uniform(0.35, 0.65, 2) * size_m
    return (float(c[0]), float(c[1]), float(-math.sin(th)), float(math.cos(th)), float(rng.uniform(20, 35)),
            float(rng.uniform(2.0, 3.5)))


def _clear_river(plan: CityPlan) -> None:
    """Remove objects and blocks within the river band (and 5 m banks), so walks stay on land."""
    d_of = plan.terrain.river_distance
    band = plan.terrain.river[4] + 5.0
    p = plan.parts
    wet = np.unique(p["bid"][d_of(p["cx"], p["cy"]) < band + 0.5 * np.maximum(p["lx"], p["ly"])])
    keep = ~np.isin(p["bid"], wet)
    plan.parts = {k: v[keep] for k, v in p.items()}
    for name, xk, yk in (("trees", "x", "y"), ("boxes", "cx", "cy"), ("poles", "x", "y")):
        t = getattr(plan, name)
        keep = d_of(t[xk], t[yk]) >= band
        setattr(plan, name, {k: v[keep] for k, v in t.items()})
    if len(plan.free_slots):
        plan.free_slots = plan.free_slots[d_of(plan.free_slots[:, 0], plan.free_slots[:, 1]) >= band]
    for d in plan.districts:
        for k, m in list(d.blocks):
            x, y = d.to_world((d.grid_u(k) + d.grid_u(k + 1)) / 2, (d.grid_v(m) + d.grid_v(m + 1)) / 2)
            if d_of(x, y) < band + 0.5 * math.hypot(d.sx, d.sy):
                d.blocks.discard((k, m))


class _Tables:
    """Row accumulator for object tables."""

    def __init__(self, *names: str) -> None:
        self.names = names
        self.rows: list[tuple] = []

    def add(self, *row: float) -> None:
        self.rows.append(row)

    def arrays(self) -> dict[str, np.ndarray]:
        a = np.array(self.rows, dtype=np.float64).reshape(-1, len(self.names))
        return {n: a[:, i] for i, n in enumerate(self.names)}


def _rect_parts(rng: np.random.Generator, kind: str, w: float, d: float) -> list[tuple[float, float, float, float]]:
    """Footprint as overlapping rectangles ``(cu, cv, lu, lv)`` inside a lot ``w × d`` centred at 0."""
    if kind == "rect":
        lu, lv = w * rng.uniform(0.6, 0.95), d * rng.uniform(0.6, 0.95)
        return [(0.0, 0.0, lu, lv)]
    t = min(w, d) * rng.uniform(0.3, 0.4)  # wing thickness
    if kind == "L":
        return [(0.0, -d / 2 + t / 2, w, t), (-w / 2 + t / 2, 0.0, t, d)]
    if kind == "U":
        return [(0.0, -d / 2 + t / 2, w, t), (-w / 2 + t / 2, 0.0, t, d), (w / 2 - t / 2, 0.0, t, d)]
    # courtyard
    return [(0.0, -d / 2 + t / 2, w, t), (0.0, d / 2 - t / 2, w, t),
            (-w / 2 + t / 2, 0.0, t, d), (w / 2 - t / 2, 0.0, t, d)]


def make_plan(seed: int, size_m: float, *, trajectory_km: float, n_trajectories: int | None = None,
              difficulty: Difficulty | None = None, style: str = "mixed") -> CityPlan:
    """Build the deterministic city plan for ``seed`` on a ``size_m × size_m`` square (metres).

    ``difficulty`` (:class:`synth.city.config.Difficulty`, default: all off) sets the terrain
    relief, park/square shares, overhangs and the amount of temporal change.
    """
    from synth.city.config import Difficulty

    dif = difficulty or Difficulty()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    srng = np.random.default_rng([int(seed), 15])  # style extras
    terrain = Terrain.random(rng, relief_m=max(dif.terrain_relief_m, 40.0) if style == "hills" else dif.terrain_relief_m)
    park_share = max(dif.park_share, 0.35) if style == "parks" else dif.park_share
    nd = max(1, int(round(size_m / 350.0)))
    edge = size_m / nd
    districts = _make_districts(rng, nd, edge)
    _apply_style(districts, style, srng)
    if style == "river":
        terrain.river = _random_river(srng, size_m)
    objects = _PlanObjects(rng, srng, park_share=park_share, square_share=dif.square_share)
    for d in districts:
        objects.fill_district(d, edge)
    plan = objects.plan(size_m, terrain, districts)
    plan.slabs = _overhangs(np.random.default_rng([int(seed), 13]), plan.parts, dif.overhang_share)
    if terrain.river is not None:
        _clear_river(plan)
    n_traj = n_trajectories or int(np.clip(round(trajectory_km / 0.6), 1, 6))
    plan.walks = _make_walks(rng, plan, trajectory_km * 1000.0 / n_traj, n_traj)
    _temporal_changes(rng, plan, dif, np.random.default_rng([int(seed), 14]))
    return plan


def _make_districts(rng: np.random.Generator, nd: int, edge: float) -> list[District]:
    """The ``nd × nd`` grid of districts, each ``edge`` metres square, with random grids and kinds."""
    districts: list[District] = []
    for i in range(nd):
        for j in range(nd):
            dc = math.hypot(i + 0.5 - nd / 2, j + 0.5 - nd / 2) / max(nd / 2, 1)
            kind = "downtown" if (dc < 0.45 and nd > 1) else ("mixed" if rng.random() < 0.4 else "residential")
            if nd == 1:
                kind = "mixed"
            angle = math.radians(float(rng.choice(np.arange(-45, 45, 5))))
            sx, sy = rng.uniform(70, 110), rng.uniform(55, 90)
            if kind == "residential":
                sx, sy = rng.uniform(80, 120), rng.uniform(45, 60)
            districts.append(District(x0=i * edge, y0=j * edge, x1=(i + 1) * edge, y1=(j + 1) * edge,
                                      angle=angle, sx=sx, sy=sy, hw=rng.uniform(4.0, 6.0), kind=kind,
                                      ou=rng.uniform(0, sx), ov=rng.uniform(0, sy)))
    return districts


class _PlanObjects:
    """Accumulates the plan's object tables (buildings, trees, boxes, poles) district by district.

    ``rng`` is the plan's main stream and ``srng`` the style-extras stream; the methods draw from them
    in the plan's historical order, so the same seed gives the same city.
    """

    def __init__(self, rng: np.random.Generator, srng: np.random.Generator, *,
                 park_share: float, square_share: float) -> None:
        self.rng, self.srng = rng, srng
        self.park_share, self.square_share = park_share, square_share
        self.parts = _Tables("cx", "cy", "lx", "ly", "ang", "h", "roof", "ridge", "bid", "epoch")
        self.trees = _Tables("x", "y", "trunk_h", "trunk_r", "crown_rx", "crown_rz", "epoch")
        self.boxes = _Tables("cx", "cy", "cz", "lx", "ly", "lz", "ang", "kind", "epoch")
        self.poles = _Tables("x", "y", "h", "r")
        self.squares: set[tuple[int, int, int]] = set()
        self.free_slots: list[tuple[float, float, float]] = []
        self.bid = 0

    def plan(self, size_m: float, terrain: Terrain, districts: list[District]) -> CityPlan:
        """The :class:`CityPlan` holding the accumulated tables (no slabs, walks or changes yet)."""
        return CityPlan(size_m=size_m, terrain=terrain, districts=districts, parts=self.parts.arrays(),
                        trees=self.trees.arrays(), boxes=self.boxes.arrays(), poles=self.poles.arrays(),
                        free_slots=np.array(self.free_slots, dtype=np.float64).reshape(-1, 3))

    def add_tree(self, x: float, y: float, big: float = 1.0) -> None:
        """One tree at ``(x, y)`` (metres), its size scaled by ``big``."""
        rng = self.rng
        rx = rng.uniform(2.0, 4.5) * big
        self.trees.add(x, y, rng.uniform(2.5, 4.0), rng.uniform(0.15, 0.3) * big, rx, rx * rng.uniform(0.8, 1.2), 0)

    def _building_style(self, d: District) -> tuple[str, float, int]:
        """Footprint kind, height (m) and roof (0 flat / 1 gable) of a new building in ``d``."""
        rng, srng = self.rng, self.srng
        if d.kind == "industrial":
            fp = str(srng.choice(["rect", "L"], p=[0.8, 0.2]))
            h = srng.uniform(6, 12)
            roof = int(srng.random() < 0.3)
        elif d.kind == "downtown":
            fp = str(rng.choice(["rect", "L", "U", "court"], p=[0.3, 0.25, 0.2, 0.25]))
            h = float(np.clip(rng.lognormal(math.log(30), 0.5), 15, 80))
            roof = 0
        elif d.kind == "mixed":
            fp = str(rng.choice(["rect", "L", "U"], p=[0.5, 0.3, 0.2]))
            h = rng.uniform(6, 25)
            roof = int(rng.random() < 0.35)
        else:
            fp = str(rng.choice(["rect", "L"], p=[0.7, 0.3]))
            h = rng.uniform(4, 8)
            roof = int(rng.random() < 0.85)
        return fp, h, roof

    def add_building(self, d: District, cu: float, cv: float, w: float, dep: float, ang_off: float) -> None:
        """One building on a ``w × dep`` lot centred at grid coordinates ``(cu, cv)`` of ``d`` (metres)."""
        ang_off += math.radians(self.srng.uniform(-d.tilt_deg, d.tilt_deg)) if d.tilt_deg else 0.0
        if d.house is not None:  # suburban: the same house on every lot
            wf, df, h, rf = d.house
            self.parts.add(*(float(v) for v in d.to_world(cu, cv)), w * wf, dep * df, d.angle + ang_off, h, 1,
                           min(w * wf, dep * df) * rf, self.bid, 0)
            self.bid += 1
            return
        fp, h, roof = self._building_style(d)
        c, s = math.cos(ang_off), math.sin(ang_off)
        for pu, pv, lu, lv in _rect_parts(self.rng, fp, w, dep):
            uu, vv = cu + c * pu - s * pv, cv + s * pu + c * pv
            x, y = d.to_world(uu, vv)
            ridge = min(lu, lv) * (self.rng.uniform(0.25, 0.45) if d.kind != "industrial" else 0.1) if roof else 0.0
            self.parts.add(float(x), float(y), lu, lv, d.angle + ang_off, h, roof, ridge, self.bid, 0)
        self.bid += 1

    def fill_district(self, d: District, edge: float) -> None:
        """All blocks of ``d``'s grid (``edge`` m district), then trees along the district margins."""
        _ensure_blocks(d, edge)
        ks = np.arange(math.floor((-edge - d.ou) / d.sx) - 1, math.ceil((edge - d.ou) / d.sx) + 2)
        ls = np.arange(math.floor((-edge - d.ov) / d.sy) - 1, math.ceil((edge - d.ov) / d.sy) + 2)
        for k in ks[:-1]:
            for m in ls[:-1]:
                self._fill_block(d, k, m)
        self._margin_trees(d)

    def _fill_block(self, d: District, k: np.integer, m: np.integer) -> None:
        """Block ``(k, m)`` of ``d``: open land if cut by the district edge, else contents and furniture."""
        inset = d.hw + SIDEWALK_M
        u0, u1 = d.grid_u(k) + inset, d.grid_u(k + 1) - inset
        v0, v1 = d.grid_v(m) + inset, d.grid_v(m + 1) - inset
        cu_, cv_ = np.array([u0, u1, u1, u0]), np.array([v0, v0, v1, v1])
        wx, wy = d.to_world(cu_, cv_)
        if not np.all(d.inside(wx, wy, 8.0)):
            # partly outside the district: open land with scattered trees where inside
            if d.inside(np.mean(wx), np.mean(wy), 0.0):
                for _ in range(int((u1 - u0) * (v1 - v0) / 300)):
                    x, y = d.to_world(self.rng.uniform(u0, u1), self.rng.uniform(v0, v1))
                    if d.inside(x, y, 10.0):
                        self.add_tree(float(x), float(y), self.rng.uniform(0.8, 1.3))
            return
        d.blocks.add((int(k), int(m)))
        self._block_contents(d, k, m, u0, u1, v0, v1)
        # street furniture along the 4 block sides (each street gets both sides from its 2 blocks)
        for (a0, a1, fixed, along_u, sgn) in ((u0, u1, v0, True, -1), (u0, u1, v1, True, 1),
                                              (v0, v1, u0, False, -1), (v0, v1, u1, False, 1)):
            self._street_side(d, (k, m, id(d)) not in self.squares, a0, a1, fixed, along_u, sgn)

    def _block_contents(self, d: District, k: np.integer, m: np.integer,
                        u0: float, u1: float, v0: float, v1: float) -> None:
        """Square, park, houses or buildings inside the block ``[u0, u1] × [v0, v1]`` (grid metres)."""
        rng = self.rng
        bw, bd = u1 - u0, v1 - v0
        mv = (v0 + v1) / 2
        r = rng.random()
        if r >= self.park_share and r < self.park_share + self.square_share:  # open square
            self.squares.add((int(k), int(m), id(d)))
        elif r < self.park_share:  # park
            for _ in range(int(bw * bd / 120)):
                x, y = d.to_world(rng.uniform(u0 + 2, u1 - 2), rng.uniform(v0 + 2, v1 - 2))
                self.add_tree(float(x), float(y), rng.uniform(0.8, 1.4))
        elif d.kind == "residential":
            for side in (-1, 1):
                self._house_row(d, side, u0, u1, v0, v1)
        else:
            nb = 1 if (d.kind in ("downtown", "industrial") and rng.random() < 0.5) else int(rng.integers(2, 4))
            lw = bw / nb
            for b in range(nb):
                self.add_building(d, u0 + lw * (b + 0.5), mv, lw * rng.uniform(0.75, 0.92),
                                  bd * rng.uniform(0.7, 0.92), 0.0)

    def _house_row(self, d: District, side: int, u0: float, u1: float, v0: float, v1: float) -> None:
        """Houses with garden trees and a hedge or fence on one half (``side`` ±1) of a residential block."""
        rng = self.rng
        dep = (v1 - v0) / 2
        mv = (v0 + v1) / 2
        u = u0
        while u < u1 - 12:
            lw = min(d.lot_w or rng.uniform(14, 24), u1 - u)
            lot_cv = mv + side * dep / 2
            self.add_building(d, u + lw / 2, lot_cv + side * dep * 0.1, lw * 0.75, dep * 0.5, 0.0)
            tx, ty = d.to_world(u + lw * rng.uniform(0.2, 0.8), mv + side * rng.uniform(1, 3))
            if rng.random() < 0.7:
                self.add_tree(float(tx), float(ty))
            # hedge or fence along the street-side lot edge
            ev = v0 + 0.4 if side < 0 else v1 - 0.4
            hx, hy = d.to_world(u + lw / 2, ev)
            if rng.random() < 0.5:
                self.boxes.add(float(hx), float(hy), 0, lw - 2.5, 0.8, rng.uniform(1.0, 1.8), d.angle, 0, 0)
            else:
                self.boxes.add(float(hx), float(hy), 0, lw - 2.5, 0.08, rng.uniform(1.0, 1.6), d.angle, 1, 0)
            u += lw

    def _street_side(self, d: District, trees_ok: bool, a0: float, a1: float, fixed: float,
                     along_u: bool, sgn: int) -> None:
        """Street trees (if ``trees_ok``), poles and parked cars / free slots along one block side.

        The side runs from ``a0`` to ``a1`` along u (``along_u``) or v at grid coordinate ``fixed``;
        ``sgn`` (±1) points from the block towards the street (grid metres).
        """
        rng = self.rng
        off = SIDEWALK_M - FURNITURE_OFFSET_M
        car_off = SIDEWALK_M + 1.1
        t = a0 + rng.uniform(3, 8)
        while t < a1 - 3:
            f = fixed + sgn * off
            x, y = d.to_world(t, f) if along_u else d.to_world(f, t)
            if (rng.random() < _STREET_TREE_P.get(d.kind, 0.75)) and trees_ok:
                self.add_tree(float(x), float(y), 0.9)
            t += rng.uniform(8, 15)
        t = a0 + rng.uniform(5, 15)
        while t < a1 - 5:
            f = fixed + sgn * off
            x, y = d.to_world(t, f) if along_u else d.to_world(f, t)
            self.poles.add(float(x), float(y), rng.uniform(5, 8), 0.12)
            t += rng.uniform(25, 40)
        t = a0 + 5
        while t < a1 - 8:
            f = fixed + sgn * car_off
            x, y = d.to_world(t + 2.3, f) if along_u else d.to_world(f, t + 2.3)
            ang = d.angle + (0.0 if along_u else math.pi / 2)
            if rng.random() < 0.45:
                self.boxes.add(float(x), float(y), 0, 4.5, 1.8, rng.uniform(1.4, 1.7), ang, 2, 0)
            else:
                self.free_slots.append((float(x), float(y), ang))
            t += 6.5

    def _margin_trees(self, d: District) -> None:
        """Trees on the district margins (arterials/parks), 3 m inside the district edge."""
        rng = self.rng
        for _ in range(int((d.x1 - d.x0) * 4 / 12)):
            side = int(rng.integers(0, 4))
            a = rng.uniform(0, 1)
            x = d.x0 + 3 + (d.x1 - d.x0 - 6) * a if side < 2 else (d.x0 + 3 if side == 2 else d.x1 - 3)
            y = (d.y0 + 3 if side == 0 else d.y1 - 3) if side < 2 else d.y0 + 3 + (d.y1 - d.y0 - 6) * a
            self.add_tree(float(x), float(y), 1.1)


def _n_full_blocks(d: District, edge: float) -> int:
    """Number of blocks of ``d``'s grid lying fully inside the district (8 m margin)."""
    ks = np.arange(math.floor((-edge - d.ou) / d.sx) - 1, math.ceil((edge - d.ou) / d.sx) + 2)
    ls = np.arange(math.floor((-edge - d.ov) / d.sy) - 1, math.ceil((edge - d.ov) / d.sy) + 2)
    inset = d.hw + SIDEWALK_M
    n = 0
    for k in ks[:-1]:
        for m in ls[:-1]:
            u0, u1 = d.grid_u(k) + inset, d.grid_u(k + 1) - inset
            v0, v1 = d.grid_v(m) + inset, d.grid_v(m + 1) - inset
            wx, wy = d.to_world(np.array([u0, u1, u1, u0]), np.array([v0, v0, v1, v1]))
            n += bool(np.all(d.inside(wx, wy, 8.0)))
    return n


def _ensure_blocks(d: District, edge: float) -> None:
    """Small districts (tiny test cities): straighten and shrink the grid until ≥ 2 blocks fit."""
    if _n_full_blocks(d, edge) >= 2:
        return
    d.angle = 0.0
    for _ in range(12):
        # centre the grid so that a whole number of blocks fits
        d.ou, d.ov = d.sx / 2, d.sy / 2
        if _n_full_blocks(d, edge) >= 2:
            return
        d.ou, d.ov = 0.0, 0.0
        if _n_full_blocks(d, edge) >= 2:
            return
        d.sx, d.sy = max(d.sx * 0.85, 30.0), max(d.sy * 0.85, 30.0)


def _make_walks(rng: np.random.Generator, plan: CityPlan, length_m: float, n: int) -> dict[str, np.ndarray]:
    """Random sidewalk walks, each ``length_m`` long, on the grids of (preferably distinct) districts."""
    walks: dict[str, np.ndarray] = {}
    order = rng.permutation(len(plan.districts))
    for w in range(n * 4):
        if len(walks) == n:
            break
        d = plan.districts[int(order[w % len(order)])]
        # valid intersections: the sidewalk corner point lies well inside the district
        o = d.hw + PATH_OFFSET_M
        half = max(d.x1 - d.x0, d.y1 - d.y0)
        ks = np.arange(math.floor((-half - d.ou) / d.sx) - 1, math.ceil((half - d.ou) / d.sx) + 2)
        ls = np.arange(math.floor((-half - d.ov) / d.sy) - 1, math.ceil((half - d.ov) / d.sy) + 2)
        K, L = np.meshgrid(ks, ls, indexing="ij")
        x, y = d.to_world(d.grid_u(K) + o, d.grid_v(L) + o)
        ok = d.inside(x, y, 15.0 if min(d.x1 - d.x0, d.y1 - d.y0) > 300 else 4.0)
        valid = {(int(a), int(b)) for a, b in zip(K[ok], L[ok], strict=True)
                 if any((a - i, b - j) in d.blocks for i in (0, 1) for j in (0, 1))}
        if not valid:
            continue
        cells = sorted(c for c in valid
                       if any((c[0] + a, c[1] + b) in valid for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))))
        if not cells:
            continue
        cur = cells[int(rng.integers(len(cells)))]
        pts = [cur]
        prev_dir = None
        total = 0.0
        steps = 0
        while total < length_m and steps < 10000:
            steps += 1
            dirs = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            cand = [dd for dd in dirs if (cur[0] + dd[0], cur[1] + dd[1]) in valid]
            if not cand:
                break
            if prev_dir is not None and len(cand) > 1:
                back = (-prev_dir[0], -prev_dir[1])
                cand = [dd for dd in cand if dd != back] or cand
            if prev_dir in cand and rng.random() < 0.5:
                dd = prev_dir
            else:
                dd = cand[int(rng.integers(len(cand)))]
            nxt = (cur[0] + dd[0], cur[1] + dd[1])
            total += d.sx if dd[0] else d.sy
            pts.append(nxt)
            cur, prev_dir = nxt, dd
        kk = np.array([p[0] for p in pts], dtype=np.float64)
        ll = np.array([p[1] for p in pts], dtype=np.float64)
        x, y = d.to_world(d.grid_u(kk) + o, d.grid_v(ll) + o)
        poly = np.stack([x, y], axis=1)
        walks[f"traj{len(walks)}"] = _truncate(poly, length_m)
    return walks


def _truncate(poly: np.ndarray, length_m: float) -> np.ndarray:
    """Cut a polyline ``(K, 2)`` to at most ``length_m`` of arc length."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= length_m:
        return poly
    i = int(np.searchsorted(cum, length_m))
    f = (length_m - cum[i - 1]) / seg[i - 1]
    end = poly[i - 1] + f * (poly[i] - poly[i - 1])
    return np.vstack([poly[:i], end])


def resample(poly: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``step_m`` along a polyline: ``(xy (M,2), yaw (M,) radians, s (M,) arc length m)``."""
    seg = np.diff(poly, axis=0)
    seglen = np.linalg.norm(seg, axis=1)
    keep = seglen > 1e-6
    if not np.any(keep):
        return poly[:1].copy(), np.zeros(1), np.zeros(1)
    seg, seglen = seg[keep], seglen[keep]
    starts = poly[:-1][keep]
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    s = np.arange(0.0, cum[-1] + 1e-9, step_m)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seglen) - 1)
    f = (s - cum[i]) / seglen[i]
    xy = starts[i] + f[:, None] * seg[i]
    yaw = np.arctan2(seg[i, 1], seg[i, 0])
    return xy, yaw, s


def _dist_to_walks(plan: CityPlan, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) from points to the nearest walk vertex sampled every 5 m."""
    if not plan.walks or x.size == 0:
        return np.full(x.shape, np.inf)
    samples = np.vstack([resample(p, 5.0)[0] for p in plan.walks.values()])
    from scipy.spatial import cKDTree

    return cKDTree(samples).query(np.stack([x, y], axis=1))[0]


def _overhangs(rng: np.random.Generator, parts: dict[str, np.ndarray], share: float) -> dict[str, np.ndarray]:
    """Overhang slabs for ``share`` of the buildings: a canopy over the sidewalk and upper-floor balconies.

    Returns a table ``cx cy z lx ly lz ang bid`` (city frame, metres; ``z`` is the slab's underside
    above the building's base height, so the scene puts it on the same base as the walls).
    """
    slabs = _Tables("cx", "cy", "z", "lx", "ly", "lz", "ang", "bid")
    if share <= 0 or parts["bid"].size == 0:
        return slabs.arrays()
    bids = np.unique(parts["bid"])
    chosen = set(bids[rng.random(bids.size) < share].tolist())
    for i in range(parts["bid"].size):
        if parts["bid"][i] not in chosen:
            continue
        cx, cy, lx, ly, ang, h = (float(parts[k][i]) for k in ("cx", "cy", "lx", "ly", "ang", "h"))
        ext = rng.uniform(1.5, 3.0)
        slabs.add(cx, cy, min(rng.uniform(3.0, 4.5), h - 0.5), lx + 2 * ext, ly + 2 * ext, 0.35, ang, parts["bid"][i])
        if h <= 8.0:
            continue
        c, s = math.cos(ang), math.sin(ang)
        long_x = lx >= ly
        length, half_d = (lx, ly / 2) if long_x else (ly, lx / 2)
        for z in np.arange(6.0, h - 2.0, 3.0):
            for side in (-1.0, 1.0):
                off = side * (half_d + 0.6)  # 1.2 m deep, outside the façade
                ou, ov = (0.0, off) if long_x else (off, 0.0)
                bl, bw = (0.5 * length, 1.2) if long_x else (1.2, 0.5 * length)
                slabs.add(cx + c * ou - s * ov, cy + s * ou + c * ov, float(z), bl, bw, 0.25, ang, parts["bid"][i])
    return slabs.arrays()


def _pick_buildings(rng: np.random.Generator, plan: CityPlan, n: int, used: set[int]) -> list[int]:
    """Ids of ``n`` distinct buildings (not in ``used``) nearest to random points along the walks."""
    p = plan.parts
    if n <= 0 or not plan.walks or p["bid"].size == 0:
        return []
    samples = np.vstack([resample(w, 5.0)[0] for w in plan.walks.values()])
    out: list[int] = []
    for _ in range(4 * n):
        if len(out) == n:
            break
        q = samples[int(rng.integers(len(samples)))]
        free = ~np.isin(p["bid"], list(used | set(out)))
        if not np.any(free):
            break
        dist = np.where(free, np.hypot(p["cx"] - q[0], p["cy"] - q[1]), np.inf)
        j = int(np.argmin(dist))
        if dist[j] < 60.0:
            out.append(int(p["bid"][j]))
    return out


def _temporal_changes(rng: np.random.Generator, plan: CityPlan, dif: Difficulty,
                      rng2: np.random.Generator) -> None:
    """Mark objects as ALS-only or ground-only and record the changes in ``plan.changes``.

    ``rng`` draws the historical changes (cars removed/moved, trees removed, one new building);
    ``rng2`` the extra ones of ``dif`` (more buildings new/removed, cars added), so that the defaults
    reproduce the historical city exactly.
    """
    als, gnd = EPOCH_CODES["als"], EPOCH_CODES["ground"]
    _car_changes(rng, plan, dif.car_change)
    p = plan.parts
    used: set[int] = set()
    if p["bid"].size and plan.walks and dif.buildings_new > 0:
        mid_poly = next(iter(plan.walks.values()))
        mid = resample(mid_poly, 1.0)[0]
        mid = mid[len(mid) // 2]
        dist = np.hypot(p["cx"] - mid[0], p["cy"] - mid[1])
        used.add(int(p["bid"][int(np.argmin(dist))]))
    new = sorted(used) + _pick_buildings(rng2, plan, dif.buildings_new - 1, used)
    removed = _pick_buildings(rng2, plan, dif.buildings_removed, set(new))
    for kind, code, bids, note in (("building_new", gnd, new, "present in the ground epoch, absent from ALS"),
                                   ("building_removed", als, removed,
                                    "present in ALS, demolished before the ground epoch")):
        for b in bids:
            sel = p["bid"] == b
            p["epoch"][sel] = code
            plan.changes.append({"type": kind, "building_id": int(b), "x": float(p["cx"][sel].mean()),
                                 "y": float(p["cy"][sel].mean()), "note": note})
    t = plan.trees
    if t["x"].size:
        dt = _dist_to_walks(plan, t["x"], t["y"])
        near = np.flatnonzero(dt < 60)
        n_rm = int(dif.tree_removed * near.size)
        for i in rng.permutation(near)[:n_rm]:
            t["epoch"][i] = als
            plan.changes.append({"type": "tree_removed", "x": float(t["x"][i]), "y": float(t["y"][i])})
    _cars_added(rng2, plan, dif.cars_added)


def _car_changes(rng: np.random.Generator, plan: CityPlan, frac: float) -> None:
    """Remove ``frac`` of the cars near walks (ALS only) and move as many along the street."""
    als, gnd = EPOCH_CODES["als"], EPOCH_CODES["ground"]
    b = plan.boxes
    cars = np.flatnonzero(b["kind"] == 2)
    if not cars.size:
        return
    dcar = _dist_to_walks(plan, b["cx"][cars], b["cy"][cars])
    near = cars[dcar < 60]
    pool = near if near.size >= 5 else cars
    pick = rng.permutation(pool)
    n_rm = max(1, int(frac * pool.size)) if frac > 0 else 0
    removed, moved = pick[:n_rm], pick[n_rm:2 * n_rm]
    b["epoch"][removed] = als
    for i in removed:
        plan.changes.append({"type": "car_removed", "x": float(b["cx"][i]), "y": float(b["cy"][i])})
    # moved cars: the ALS-epoch car stays, the ground-epoch one is shifted along the street
    new_rows = []
    for i in moved:
        shift = rng.choice([-1.0, 1.0]) * rng.uniform(6.5, 13.0)
        ang = b["ang"][i]
        row = {k: v[i] for k, v in b.items()}
        row["cx"] += shift * math.cos(ang)
        row["cy"] += shift * math.sin(ang)
        row["epoch"] = gnd
        b["epoch"][i] = als
        new_rows.append(row)
        plan.changes.append({"type": "car_moved", "x": float(b["cx"][i]), "y": float(b["cy"][i]),
                             "to_x": float(row["cx"]), "to_y": float(row["cy"])})
    for k in b:
        b[k] = np.concatenate([b[k], np.array([r[k] for r in new_rows], dtype=np.float64)])


def _cars_added(rng: np.random.Generator, plan: CityPlan, frac: float) -> None:
    """Park ground-epoch-only cars in ``frac`` of the empty parking slots within 60 m of a walk."""
    fs = plan.free_slots
    if frac <= 0 or len(fs) == 0:
        return
    near = np.flatnonzero(_dist_to_walks(plan, fs[:, 0], fs[:, 1]) < 60)
    pick = rng.permutation(near)[:int(round(frac * near.size))]
    if pick.size == 0:
        return
    b = plan.boxes
    row = {"cx": fs[pick, 0], "cy": fs[pick, 1], "cz": np.zeros(pick.size), "lx": np.full(pick.size, 4.5),
           "ly": np.full(pick.size, 1.8), "lz": rng.uniform(1.4, 1.7, pick.size), "ang": fs[pick, 2],
           "kind": np.full(pick.size, 2.0), "epoch": np.full(pick.size, float(EPOCH_CODES["ground"]))}
    for k in b:
        b[k] = np.concatenate([b[k], row[k]])
    for i in pick:
        plan.changes.append({"type": "car_added", "x": float(fs[i, 0]), "y": float(fs[i, 1])})
