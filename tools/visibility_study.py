"""Study (prints figures): the partial-view stage of the pipeline at several coverage thresholds and row counts.

Runs the pipeline's single-query path as ``agloc eval`` does (unknown heading: the eval's seeded yaws; the model's
own rotations; no re-ranker) over an in-memory evaluation set with its tiles' occupancy, once per
``visibility_coverage`` x ``visibility_top`` (:class:`model.pipeline.QueryConfig`), and prints AR@1, AR@5 and AR@20
of each, the number of partial views and the seconds the stage took. The default threshold and row count were
chosen on the validation cities (data_plan.md, tenth use) with an earlier form of this study that masked the
tiles' points rather than their occupancy (the same figures where both were run), e.g.:

    .venv/bin/python tools/visibility_study.py polar_ensemble_oriented data/ds-va02 0 --coverage 0.3,0.4,0.5 --top 20,100
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.campus3d import Campus3D  # noqa: E402
from model.contract import POSITIVE_RADIUS_M  # noqa: E402
from model.embed import Embedder  # noqa: E402
from model.evaluate import embed_points, load_eval_set  # noqa: E402
from model.pipeline import RERANK_NONE, InMemoryDatabase, Pipeline, Query, QueryConfig, embed_query  # noqa: E402
from model.train import rotate_batch  # noqa: E402
from model.visibility import visible_sectors  # noqa: E402


def unit(x: np.ndarray) -> np.ndarray:
    """Rows (last axis) L2-normalised."""
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="shipped model name or weights path (a network that reads the polar occupancy)")
    ap.add_argument("data", help="data-set root")
    ap.add_argument("eval_set", type=int, help="evaluation set index")
    ap.add_argument("--coverage", default="0.3,0.4,0.5,0.6,0.75", help="visibility_coverage values (comma-separated)")
    ap.add_argument("--top", default="20", help="visibility_top values (comma-separated)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the query yaws (the eval's unknown heading)")
    args = ap.parse_args(argv)

    emb = Embedder.load(args.model, device="cpu")
    if emb.grid is None:
        raise SystemExit(f"{args.model} reads no polar occupancy: there is nothing to mask")
    data = load_eval_set(Campus3D(args.data), args.eval_set)
    fd = unit(embed_points(emb, data.database))
    occupancy = np.concatenate([emb.occupancy(data.database[i : i + 256]) for i in range(0, len(fd), 256)])
    points = rotate_batch(data.queries, args.seed)[0]
    turns = np.concatenate([embed_query(emb, points[i : i + 32]) for i in range(0, len(points), 32)])
    if turns.ndim != 3:
        raise SystemExit(f"{args.model} is queried under one rotation: the stage needs several")
    positive = np.hypot(*(data.q_xy[:, None] - data.d_xy[None]).transpose(2, 0, 1)) < POSITIVE_RADIUS_M
    coverage = np.array([visible_sectors(p, emb.grid[1]).mean() for p in points])
    pipe = Pipeline(InMemoryDatabase(fd, occupancy=occupancy), emb,
                    config=QueryConfig(top_k=20, shortlist=100, rerank=RERANK_NONE, verify=False))
    print(f"{data.name or args.data} set {args.eval_set}: {len(points)} queries, median coverage {np.median(coverage):.2f}")
    for top in (int(t) for t in args.top.split(",")):
        for th in [0.0, *(float(c) for c in args.coverage.split(","))]:
            t0 = time.time()
            answers = pipe.locate(turns, pipe.resolve(visibility_coverage=th, visibility_top=top),
                                  queries=[Query(xyz=p, points=p) for p in points])
            hit = np.stack([positive[q, c.rows[c.order()[:20]]] for q, (c, _) in enumerate(answers)])
            figures = ", ".join(f"AR@{n} {100 * hit[:, :n].any(1).mean():.1f} %" for n in (1, 5, 20))
            label = "cosine order" if th == 0 else f"coverage < {th:.2f}, top {top}: {(coverage < th).sum()} partial"
            print(f"{label}: {figures} ({time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
