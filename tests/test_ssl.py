"""Patch-level SSL: octree neighbours on a hand-made octree, positive selection, loss, EMA teacher."""

from __future__ import annotations

import pytest
import torch

from model.network.config import get_config
from model.network.model import RetrievalModel
from model.network.octree_input import OctreeBatch, synthetic_submaps
from model.network.ssl import (
    PatchSSLHeads,
    PatchSSLLoss,
    Teacher,
    ema_update,
    patch_neighbours,
    select_positives,
    teacher_momentum,
)

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def _cell_centres(cells: list[tuple[int, int, int]], depth: int) -> torch.Tensor:
    size = 2.0 / (1 << depth)
    return torch.tensor([[-1.0 + size * (c + 0.5) for c in cell] for cell in cells])


def test_patch_neighbours_on_hand_made_octree() -> None:
    a = [(0, 0, 0), (1, 0, 0), (1, 1, 1), (0, 0, 2), (7, 7, 7)]
    b = [(1, 0, 1)] * 5  # a second cloud touching A's (0,0,0) cell: must not be A's neighbour
    pts = torch.stack([_cell_centres(a, 3), _cell_centres(b, 3)])
    ob = OctreeBatch.from_points(pts, depth=3, full_depth=1)
    xyz = ob.xyz(3)
    bid = ob.batch_id(3)
    nodes = {(int(bid[i]), *map(int, xyz[i])): i for i in range(xyz.shape[0])}
    assert len(nodes) == 6
    neigh = patch_neighbours(ob, 3)
    assert neigh.shape == (6, 26)

    def neighbours_of(key: tuple[int, int, int, int]) -> set[tuple[int, ...]]:
        row = neigh[nodes[key]]
        return {(int(bid[j]), *map(int, xyz[j])) for j in row.tolist() if j >= 0}

    assert neighbours_of((0, 0, 0, 0)) == {(0, 1, 0, 0), (0, 1, 1, 1)}
    assert neighbours_of((0, 1, 0, 0)) == {(0, 0, 0, 0), (0, 1, 1, 1)}
    assert neighbours_of((0, 0, 0, 2)) == {(0, 1, 1, 1)}
    assert neighbours_of((0, 7, 7, 7)) == set()
    assert neighbours_of((1, 1, 0, 1)) == set()
    # coarser depth 2: (0,0,0), (1,0,0), (1,1,1) share parent (0,0,0); (0,0,2) -> (0,0,1) is adjacent to it
    neigh2 = patch_neighbours(ob, 2)
    xyz2, bid2 = ob.xyz(2), ob.batch_id(2)
    i = next(i for i in range(xyz2.shape[0]) if int(bid2[i]) == 0 and xyz2[i].tolist() == [0, 0, 0])
    got = {tuple(xyz2[j].tolist()) for j in neigh2[i].tolist() if j >= 0}
    assert got == {(0, 0, 1)}


def test_select_positives_top_k_cosine() -> None:
    feats = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [1.0, 0.2], [-1.0, 0.0]])
    neigh = torch.tensor([[1, 2, 3, 4, -1], [0, -1, -1, -1, -1], [-1, -1, -1, -1, -1], [0, 1, -1, -1, -1], [0, 2, -1, -1, -1]])
    idx, valid = select_positives(feats, neigh, k=2)
    assert idx.shape == valid.shape == (5, 2)
    assert set(idx[0].tolist()) == {1, 3} and valid[0].all()
    assert idx[1, 0] == 0 and valid[1].tolist() == [True, False]
    assert not valid[2].any()
    assert idx[4, 0] == 2  # cos(-x, y) = 0 > cos(-x, x) = -1


def _setup(seed: int = 0) -> tuple:
    torch.manual_seed(seed)
    cfg = get_config("tiny")
    model = RetrievalModel(cfg)
    heads = PatchSSLHeads(cfg, {d: model.backbone.channels(d) for d in cfg.feature_depths})
    teacher = Teacher(model, heads)
    return cfg, model, heads, teacher


def test_ema_updates_only_teacher() -> None:
    _, model, heads, teacher = _setup()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    before_s = [p.detach().clone() for p in model.parameters()]
    before_t = [p.detach().clone() for p in teacher.parts[0].parameters()]
    m = 0.9
    ema_update(model, teacher.parts[0], m)
    for s0, s, t0, t in zip(before_s, model.parameters(), before_t, teacher.parts[0].parameters(), strict=True):
        assert torch.equal(s0, s)  # student unchanged
        torch.testing.assert_close(t, m * t0 + (1 - m) * s0)
    assert all(not p.requires_grad for p in teacher.parameters())
    teacher.update(model, heads, momentum=0.0)
    for s, t in zip(model.parameters(), teacher.parts[0].parameters(), strict=True):
        assert torch.equal(s, t)


def test_teacher_momentum_schedule() -> None:
    cfg = get_config("paper")
    assert cfg.warmup_epochs == 20 and cfg.ema_momentum == 0.996
    assert teacher_momentum(0, cfg) == 0.0 and teacher_momentum(19, cfg) == 0.0
    assert teacher_momentum(20, cfg) == 0.996


def test_ssl_loss_gradients_and_stats() -> None:
    cfg, model, heads, teacher = _setup()
    loss_fn = PatchSSLLoss(cfg).train()
    pts = torch.from_numpy(synthetic_submaps(2, 512, seed=1))
    out = model(pts, return_patches=True)
    with torch.no_grad():
        t_out = teacher.parts[0].forward_batch(out.batch)
    center0 = loss_fn.center4.clone()
    loss, stats = loss_fn(out.batch, out.patches, t_out.patches, heads, teacher.parts[1])
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert heads.head["4"].prototypes.grad is not None
    assert heads.agg["3"].blocks[0].q.weight.grad is not None  # symmetric term trains the student module
    assert model.backbone.stem.downs[0].weight.grad is not None
    assert all(p.grad is None for p in teacher.parameters())
    assert not torch.equal(center0, loss_fn.center4)
    for d in cfg.feature_depths:
        assert 0.0 <= stats[f"ssl/teacher_entropy@{d}"] <= float(torch.log(torch.tensor(cfg.ssl_out_dim))) + 1e-4
        assert 0.0 < stats[f"ssl/positives@{d}"] <= cfg.ssl_positives


def test_ssl_loss_deterministic() -> None:
    pts = torch.from_numpy(synthetic_submaps(2, 512, seed=2))
    losses = []
    for _ in range(2):
        cfg, model, heads, teacher = _setup(seed=5)
        out = model(pts, return_patches=True)
        t_out = teacher.parts[0].forward_batch(out.batch)
        loss, _ = PatchSSLLoss(cfg)(out.batch, out.patches, t_out.patches, heads, teacher.parts[1])
        losses.append(float(loss.detach()))
    assert losses[0] == losses[1]


def test_training_objective_step() -> None:
    from model.network.objective import TrainingObjective

    torch.manual_seed(0)
    cfg = get_config("tiny")
    obj = TrainingObjective(RetrievalModel(cfg), cfg)
    trainable = list(obj.parameters())
    assert all(p.requires_grad for p in trainable)
    assert len(trainable) == len(list(obj.model.parameters())) + len(list(obj.heads.parameters()))
    opt = torch.optim.AdamW(trainable, lr=1e-3)
    pts = torch.from_numpy(synthetic_submaps(4, 512, seed=3))
    loss, stats = obj(pts[:2], pts[2:], torch.eye(2, dtype=torch.bool))
    opt.zero_grad()
    loss.backward()
    opt.step()
    assert torch.isfinite(loss) and "ssl/teacher_entropy@4" in stats and "triplet/active" in stats
    t_before = [p.clone() for p in obj.teacher.parameters()]
    assert obj.update_teacher(epoch=cfg.warmup_epochs) == cfg.ema_momentum
    assert any(not torch.equal(a, b) for a, b in zip(t_before, obj.teacher.parameters(), strict=True))
