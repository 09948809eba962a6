"""Training loop: a tiny run lowers the loss; checkpoint + resume equals an uninterrupted run."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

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


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tinyds") / "ds")


def _kw() -> dict:
    return dict(config="tiny", seed=3, batch_queries=4, lr=2e-3, device="cpu", max_steps_per_epoch=2,
                val_queries=3, val_database=8, progress=False, num_threads=1)


def test_augment_keeps_shape_and_range() -> None:
    from model.train import augment, rotate_batch

    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (4096, 3)).astype(np.float32)
    a = augment(p, rng)
    assert a.shape == p.shape and a.dtype == np.float32 and np.abs(a).max() <= 1.0
    r, yaws = rotate_batch(p[None], seed=1)
    r2, _ = rotate_batch(p[None], seed=1)
    assert np.array_equal(r, r2) and yaws.shape == (1,)
    # rotation by 90 degrees keeps every point inside the square
    from model.train import rotate_z

    q = rotate_z(p, np.pi / 2, rng)
    assert np.allclose(q[:, 0], -p[:, 1], atol=1e-6) and np.allclose(q[:, 1], p[:, 0], atol=1e-6)


def test_pair_masks() -> None:
    from model.train import pair_masks

    q = np.array([[0.0, 0.0]])
    d = np.array([[50.0, 0.0], [150.0, 0.0], [300.0, 0.0], [10.0, 0.0]])
    pos, neg = pair_masks(q, np.array([0]), d, np.array([0, 0, 0, 1]))
    assert pos.tolist() == [[True, False, False, False]]
    assert neg.tolist() == [[False, False, True, True]]


def test_tiny_training_lowers_loss(tiny_root: Path, tmp_path: Path) -> None:
    from model.embed import Embedder
    from model.train import train

    # one full batch (all 12 training queries) per epoch, no augmentation: the epochs are comparable
    kw = _kw() | {"batch_queries": 12, "max_steps_per_epoch": 1}
    s = train(tiny_root, tmp_path / "run", epochs=6, ssl=True, augmentation={"rotate": False, "jitter_sigma": 0.0,
              "dropout_max": 0.0}, **kw)
    h = s["history"]
    assert s["finished"] and len(h) == 6 and s["global_step"] == 6
    for key in ("mean/loss/total", "mean/loss/global"):
        first, last = h[0][key], np.mean([e[key] for e in h[-2:]])
        assert last < 0.9 * first, (key, [e[key] for e in h])
    assert "mean/ssl/loss" in h[0] and "val/ar1" in h[0]
    lines = (tmp_path / "run" / "log.jsonl").read_text().splitlines()
    assert len(lines) == 6 and "ssl/teacher_entropy" in json.loads(lines[0])
    emb = Embedder.load(tmp_path / "run" / "final.safetensors", device="cpu")
    assert emb.model_hash == s["model_hash"]
    card = json.loads((tmp_path / "run" / "final.json").read_text())
    assert card["training"]["ssl"] is True and card["training"]["epochs"] == 6
    assert card["training"]["hyperparameters"]["ssl_warmup_epochs"] == 1


def test_resume_is_exact(tiny_root: Path, tmp_path: Path) -> None:
    from model.train import CHECKPOINT, load_checkpoint_model, train

    kw = _kw() | {"nce_weight": 1.0}
    train(tiny_root, tmp_path / "full", epochs=2, ssl=True, **kw)
    part = train(tiny_root, tmp_path / "split", epochs=2, ssl=True, stop_after_epochs=1, **kw)
    assert not part["finished"] and part["epochs_done"] == 1
    ck = torch.load(tmp_path / "split" / CHECKPOINT, weights_only=True)
    assert ck["epoch"] == 1
    done = train(tiny_root, tmp_path / "split", epochs=2, ssl=True, resume=True, **kw)
    assert done["finished"] and done["global_step"] == 4
    a, _, cka = load_checkpoint_model(tmp_path / "full" / CHECKPOINT)
    b, _, ckb = load_checkpoint_model(tmp_path / "split" / CHECKPOINT)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    for k in cka["state"]:
        assert torch.equal(cka["state"][k], ckb["state"][k]), k
    with pytest.raises(ValueError, match="different run"):
        train(tiny_root, tmp_path / "split", epochs=3, ssl=True, resume=True, **kw)


def test_info_nce() -> None:
    from model.train import info_nce

    f = torch.nn.functional.normalize(torch.randn(4, 8, generator=torch.Generator().manual_seed(0)), dim=1)
    eye = torch.eye(4, dtype=torch.bool)
    perfect = info_nce(f, f, eye, ~eye, 0.1)
    shuffled = info_nce(f, f.roll(1, 0), eye, ~eye, 0.1)
    assert float(perfect) < float(shuffled)
    same = info_nce(f[:1].expand(4, 8), f[:1].expand(4, 8), eye, ~eye, 0.1)  # collapse: log(4)
    assert float(same) == pytest.approx(float(np.log(4)), rel=1e-5)


def test_no_ssl_run(tiny_root: Path, tmp_path: Path) -> None:
    from model.train import train

    s = train(tiny_root, tmp_path / "nossl", epochs=1, ssl=False, nce_weight=0.0, **_kw())
    assert s["finished"] and "mean/ssl/loss" not in s["history"][0]
    assert s["hparams"]["ssl_weight"] == 0.0 and s["hparams"]["global_loss"] == "batch-hard triplet"


def test_cli_train_and_info(tiny_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from model.commands import configure_info, configure_train, run_info, run_train

    p = argparse.ArgumentParser()
    configure_train(p)
    args = p.parse_args([str(tiny_root), "--out", str(tmp_path / "cli"), "--config", "tiny", "--epochs", "1",
                         "--steps-per-epoch", "1", "--batch-queries", "2", "--no-ssl", "--device", "cpu",
                         "--no-progress", "--threads", "1"])
    assert run_train(args) == 0
    assert (tmp_path / "cli" / "final.safetensors").is_file()
    p = argparse.ArgumentParser()
    configure_info(p)
    assert run_info(p.parse_args(["--config", "tiny", "--weights", str(tmp_path / "cli" / "final.safetensors")])) == 0
    out = capsys.readouterr().out
    assert "parameters (retrieval network)" in out and "ssl False" in out


def test_multi_similarity_value_and_gradient_sign() -> None:
    from model.network.losses import multi_similarity

    q = torch.tensor([[1.0, 0.0]], requires_grad=True)
    d = torch.tensor([[0.6, 0.8], [0.8, 0.6]])  # s = 0.6 (positive), 0.8 (a negative closer than it)
    pos = torch.tensor([[True, False]])
    loss, st = multi_similarity(q, d, pos, ~pos, alpha=2.0, beta=50.0, base=0.5, mining_eps=0.1)
    want = np.log1p(np.exp(-2.0 * 0.1)) / 2.0 + np.log1p(np.exp(50.0 * 0.3)) / 50.0
    assert float(loss.detach()) == pytest.approx(want, rel=1e-5) and st["ms/mined_neg"] == 1.0
    loss.backward()
    # d loss / d q = -w_p d_p + w_n d_n: moving q toward the positive (away from the negative) lowers it
    step = torch.tensor([0.6, 0.8]) - torch.tensor([1.0, 0.0])
    assert float(q.grad @ step) < 0
    assert float(q.grad @ (torch.tensor([0.8, 0.6]) - torch.tensor([1.0, 0.0]))) > 0
    # an easy negative (s_n <= min s_p - eps) is not mined, and the positive beats every negative by
    # more than eps: nothing left to learn, the loss is 0
    far = torch.tensor([[0.6, 0.8], [-1.0, 0.0]])
    loss2, st2 = multi_similarity(q.detach(), far, pos, ~pos)
    assert st2["ms/mined_neg"] == 0.0 and float(loss2) == 0.0


def test_multi_similarity_no_collapse_on_separable_set() -> None:
    """A linear embedding started near collapse (every descriptor ~ one point) separates 6 classes
    with MS alone; the batch-hard triplet reaches its collapse value (the margin) from the same start."""
    from model.network.losses import batch_hard_triplet, effective_rank, multi_similarity

    g = torch.Generator().manual_seed(0)
    centres = torch.randn(6, 16, generator=g) * 3
    labels = torch.arange(6).repeat_interleave(4)
    x = centres[labels] + 0.3 * torch.randn(24, 16, generator=g)
    same = labels[:, None] == labels[None, :]
    pos, neg = same & ~torch.eye(24, dtype=torch.bool), ~same

    def fit(loss_fn) -> torch.Tensor:
        torch.manual_seed(0)
        w = torch.nn.Parameter(0.01 * torch.randn(16, 8))
        b = torch.nn.Parameter(torch.ones(8))  # the shared bias puts every descriptor at one point
        opt = torch.optim.Adam([w, b], lr=0.05)
        for _ in range(150):
            f = torch.nn.functional.normalize(x @ w + b, dim=1)
            loss, _ = loss_fn(f, f, pos, neg)
            opt.zero_grad()
            loss.backward()
            opt.step()
        return torch.nn.functional.normalize(x @ w + b, dim=1).detach()

    f = fit(multi_similarity)
    sim = (f @ f.T).masked_fill(torch.eye(24, dtype=torch.bool), -2.0)
    assert bool((labels[sim.argmax(1)] == labels).all())
    assert effective_rank(f) > 3.0
    start = torch.nn.functional.normalize(x @ (0.01 * torch.randn(16, 8, generator=g)) + torch.ones(8), dim=1)
    assert float((start @ start.T)[neg].mean()) > 0.95  # the start: every pair nearly identical
    assert float((f @ f.T)[neg].mean()) < 0.3  # after: other classes spread apart
    trip, _ = batch_hard_triplet(start, start, pos, neg, margin=0.3)
    assert float(trip) == pytest.approx(0.3, abs=0.02)  # what the triplet sees at the start: no signal


def test_effective_rank() -> None:
    from model.network.losses import effective_rank

    g = torch.Generator().manual_seed(1)
    line = torch.randn(200, 1, generator=g) * torch.randn(1, 16, generator=g)
    assert effective_rank(line) == pytest.approx(1.0, abs=1e-3)
    iso = torch.randn(4000, 16, generator=g)
    assert 15.0 < effective_rank(iso) <= 16.0
    assert effective_rank(torch.ones(10, 4)) == 0.0


def test_info_nce_extra_negatives() -> None:
    from model.train import info_nce

    f = torch.nn.functional.normalize(torch.randn(4, 8, generator=torch.Generator().manual_seed(2)), dim=1)
    pos = torch.zeros(4, 6, dtype=torch.bool)
    pos[:, :4] = torch.eye(4, dtype=torch.bool)
    eye = pos[:, :4]
    base = info_nce(f, f, eye, ~eye, 0.1)
    hard = info_nce(f, torch.cat([f, f[:2]]), pos, ~pos, 0.1)  # two negatives equal to queries 0, 1
    easy = info_nce(f, torch.cat([f, -f[:2]]), pos, ~pos, 0.1)
    assert float(hard) > float(easy) >= float(base) - 1e-6


def test_hard_negatives_are_distant_and_similar() -> None:
    from model.train import CloudSet, distant_mask, pick_hard_negatives

    xy = np.array([[0.0, 0.0], [50.0, 0.0], [250.0, 0.0], [400.0, 0.0], [0.0, 0.0], [600.0, 0.0]])
    aerial = CloudSet(np.zeros((6, 1, 3), np.float32), xy, np.array([0, 0, 0, 0, 1, 0]))
    allowed = distant_mask(aerial, np.array([[0.0, 0.0]]), np.array([0]), 200.0)
    assert allowed.tolist() == [False, False, True, True, True, True]
    bank = np.eye(6, 4, dtype=np.float32)[[0, 1, 2, 3, 0, 1]]
    bank[3] = bank[0]  # row 3 looks like the anchor 0; so does row 4 (other city)
    seen = np.ones(6, bool)
    rng = np.random.default_rng(0)
    got = pick_hard_negatives(bank, seen, np.array([0]), allowed, 2, rng, pool=1)
    assert sorted(got.tolist()) == [3, 4]
    cold = pick_hard_negatives(bank, np.zeros(6, bool), np.array([0]), allowed, 3, rng)
    assert len(set(cold.tolist())) == 3 and set(cold.tolist()) <= {2, 3, 4, 5}


def test_ms_hard_negatives_resume_is_exact(tiny_root: Path, tmp_path: Path) -> None:
    from model.train import CHECKPOINT, train

    kw = _kw() | {"nce_weight": 0.0, "global_loss": "ms", "hard_negatives": 3, "ssl": False}
    full = train(tiny_root, tmp_path / "full", epochs=2, **kw)
    assert full["hparams"]["global_loss"].startswith("multi-similarity") and full["hparams"]["hard_negatives"] == 3
    train(tiny_root, tmp_path / "split", epochs=2, stop_after_epochs=1, **kw)
    train(tiny_root, tmp_path / "split", epochs=2, resume=True, **kw)
    a = torch.load(tmp_path / "full" / CHECKPOINT, weights_only=True)
    b = torch.load(tmp_path / "split" / CHECKPOINT, weights_only=True)
    assert bool(a["bank_seen"].any()) and torch.equal(a["bank"], b["bank"])
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k
    assert "val/erank_db" in full["history"][-1] and "val/ar20" in full["history"][-1]
    with pytest.raises(ValueError, match="different run"):
        train(tiny_root, tmp_path / "split", epochs=2, resume=True, **(kw | {"global_loss": "triplet"}))


def test_init_from_weights(tiny_root: Path, tmp_path: Path) -> None:
    from model.embed import Embedder
    from model.train import train

    first = train(tiny_root, tmp_path / "a", epochs=1, ssl=False, **_kw())
    # zero steps of training after the init: the weights must be the init's, not the seed's
    kw = _kw() | {"lr": 0.0, "seed": 99}
    s = train(tiny_root, tmp_path / "b", epochs=1, ssl=False, init=first["weights"], **kw)
    assert s["hparams"]["init"].startswith(first["weights"])
    a = dict(Embedder.load(first["weights"], device="cpu").model.named_parameters())
    b = dict(Embedder.load(s["weights"], device="cpu").model.named_parameters())  # (norm statistics move)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert train(tiny_root, tmp_path / "c", epochs=1, ssl=False, **kw)["model_hash"] != s["model_hash"]


def test_training_objective_ms() -> None:
    from model.network.config import get_config
    from model.network.model import RetrievalModel
    from model.network.objective import TrainingObjective

    cfg = get_config("tiny")
    torch.manual_seed(0)
    obj = TrainingObjective(RetrievalModel(cfg), cfg, global_loss="ms")
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(4, 4096, 3, generator=g) * 2 - 1
    loss, st = obj(pts[:2], pts[2:], torch.eye(2, dtype=torch.bool))
    assert np.isfinite(float(loss.detach())) and "ms/pos_sim" in st
    with pytest.raises(ValueError, match="global loss"):
        TrainingObjective(RetrievalModel(cfg), cfg, global_loss="arcface")
