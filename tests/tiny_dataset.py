"""A two-city CS-Campus3D-layout data set of box buildings, small enough for unit tests (training, evaluation,
ensembles, heading test-time augmentation)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

SUB = "umd_aerial_cloud_20m_100coverage_4096"


def _scene(seed: int, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Box buildings: (roof points (R, 3), wall points (W, 3)) in metres."""
    rng = np.random.default_rng(seed)
    roofs, walls = [], []
    for _ in range(int(size * size / 900)):
        c = rng.uniform(0, size, 2)
        half = rng.uniform(3, 10, 2)
        h = rng.uniform(5, 25)
        u = rng.uniform(-1, 1, (60, 2))
        roofs.append(np.column_stack([c + half * u, np.full(60, h)]))
        t = rng.uniform(-1, 1, 120)
        side = rng.integers(0, 4, 120)
        xy = np.column_stack([c[0] + half[0] * t, c[1] + half[1] * np.where(side == 0, -1.0, 1.0)])
        sw = side >= 2
        xy[sw] = np.column_stack([c[0] + half[0] * np.where(side[sw] == 2, -1.0, 1.0), c[1] + half[1] * t[sw]])
        walls.append(np.column_stack([xy, rng.uniform(0, h, 120)]))
    return np.concatenate(roofs), np.concatenate(walls)


def _submap(pts: np.ndarray, c: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    keep = np.abs(pts[:, :2] - c).max(1) < 50
    sel = pts[keep]
    if len(sel) == 0:
        sel = np.array([[c[0], c[1], 0.0]])
    idx = rng.choice(len(sel), 4096, replace=True)
    p = sel[idx].copy()
    p[:, :2] = (p[:, :2] - c) / 50.0
    p[:, 2] = p[:, 2] / 50.0 - 0.5
    p += rng.normal(0, 0.003, p.shape)
    return np.clip(p, -1, 1).astype(np.float64)


def make_tiny_dataset(root: Path, size: float = 400.0) -> Path:
    """A two-city CS-Campus3D-layout data set: city ``tiny`` (train + within-city test trajectory) and
    city ``held`` (held-out). Aerial: roofs + upper walls on a 40 m grid; ground: walls below 8 m."""
    root.mkdir(parents=True, exist_ok=True)
    catalog: dict[int, dict] = {}
    eval_db: list[dict] = []
    eval_q: list[dict] = []
    names = []

    def write(seq: str, name: str, arr: np.ndarray) -> str:
        rel = f"umd/{seq}/{SUB}/{name}.bin"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        arr.tofile(root / rel)
        return rel

    for city, seed, role in (("tiny", 1, "train"), ("held", 2, "test")):
        roofs, walls = _scene(seed, size)
        aerial_pts = np.concatenate([roofs, walls[walls[:, 2] > 3]])
        ground_pts = walls[walls[:, 2] < 8]
        rng = np.random.default_rng(seed + 100)
        g = np.arange(20.0, size - 10, 60.0)
        centres = np.array([[x, y] for x in g for y in g])
        db = {}
        for i, c in enumerate(centres):
            rel = write(f"{city}_aerial", f"a{i}", _submap(aerial_pts, c, rng))
            db[i] = {"query": rel, "northing": float(c[1]), "easting": float(c[0])}
        trajs = {"traj0": np.column_stack([np.linspace(15, size - 15, 12), np.linspace(15, size - 15, 12)]),
                 "traj1": np.column_stack([np.full(8, size * 0.6), np.linspace(20, size - 20, 8)])}
        ground = {t: [write(f"{city}_ground_{t}", f"g{j}", _submap(ground_pts, c, rng)) for j, c in enumerate(xy)]
                  for t, xy in trajs.items()}
        if role == "train":
            for i in db:
                catalog[len(catalog)] = dict(db[i])
            for j, rel in enumerate(ground["traj0"]):
                c = trajs["traj0"][j]
                catalog[len(catalog)] = {"query": rel, "northing": float(c[1]), "easting": float(c[0])}
            test = [("traj1", trajs["traj1"], ground["traj1"])]
            names.append(f"{city} (within-city: traj1)")
        else:
            test = [(t, trajs[t], ground[t]) for t in trajs]
            names.append(f"{city} (held-out city)")
        qs = {}
        for _t, xy, rels in test:
            for c, rel in zip(xy, rels, strict=True):
                d = np.linalg.norm(centres - c, axis=1)
                qs[len(qs)] = {"query": rel, "northing": float(c[1]), "easting": float(c[0])}
                qs[len(qs) - 1][len(eval_db)] = np.nonzero(d < 100)[0].tolist()
        eval_db.append(db)
        eval_q.append(qs)
    for qs in eval_q:
        for item in qs.values():
            for m in range(len(eval_db)):
                item.setdefault(m, [])
    for name, obj in (("training_queries_umd_4096.pickle", catalog), ("umd_evaluation_database.pickle", eval_db),
                      ("umd_evaluation_query.pickle", eval_q)):
        with (root / name).open("wb") as f:
            pickle.dump(obj, f)
    build = {"cities": {"tiny": {"seed": 1, "role": "train"}, "held": {"seed": 2, "role": "test"}},
             "params": {"positive_radius": 100.0, "negative_radius": 200.0},
             "evaluation_sets": [{"index": k, "name": n} for k, n in enumerate(names)]}
    (root / "build.json").write_text(json.dumps(build))
    return root
