"""Retrieval network: window machinery, block shapes/determinism, model, paper config, losses, Embedder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.embed import Embedder, load_any, save_model
from model.errors import InvalidPointCloud
from model.network.aggregator import MultiScaleAggregator, to_padded_batch
from model.network.attention import OctFormerBlock
from model.network.config import NetworkConfig, count_parameters, describe, get_config
from model.network.losses import batch_hard_triplet, squared_distances, total_loss
from model.network.model import RetrievalModel
from model.network.octree_input import OctreeBatch, synthetic_submaps
from model.network.windows import build_layout, dilate, pad_sequence, undilate

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_pad_dilate_reverse_mask() -> None:
    counts = torch.tensor([5, 3])
    x = torch.arange(8).float().unsqueeze(1)
    xp = pad_sequence(x, counts, multiple=4, value=-1)
    assert xp.squeeze(1).tolist() == [0, 1, 2, 3, 4, -1, -1, -1, 5, 6, 7, -1]
    w = dilate(xp, window=2, dilation=2)  # blocks of K*D = 4 tokens, windows take every 2nd token
    assert w.squeeze(-1).tolist() == [[0, 2], [1, 3], [4, -1], [-1, -1], [5, 7], [6, -1]]
    assert torch.equal(undilate(w, 2, 2), xp)


def test_layout_round_trip_and_no_cross_cloud_windows() -> None:
    torch.manual_seed(0)
    counts = torch.tensor([37, 5, 20])
    xyz = torch.randint(0, 16, (62, 3))
    for k, d in [(8, 1), (8, 2), (4, 4)]:
        lay = build_layout(counts, xyz, k, d)
        x = torch.randn(62, 3)
        xw = lay.to_windows(x)
        assert xw.shape == (lay.num_windows, k, 3)
        assert torch.equal(lay.from_windows(xw), x)
        bid = torch.repeat_interleave(torch.arange(3), counts)
        for row, ok in zip(lay.node, lay.valid, strict=True):
            assert len(set(bid[row[ok]].tolist())) <= 1
        assert (xw[~lay.valid] == 0).all()
        assert lay.rel_index.shape == (3, lay.num_windows * k * k)
        rel = lay.rel_index.view(3, lay.num_windows, k, k)
        b = lay.bound
        assert (rel[:, ~lay.valid.unsqueeze(1).expand(-1, k, -1)] == 2 * b + 1).all()  # padding keys -> mask row
        w0 = lay.node[0]
        if lay.valid[0, :2].all():  # offset of key 1 relative to query 0, clamped, shifted by b
            expect = (xyz[w0[0]] - xyz[w0[1]]).clamp(-b, b) + b
            assert rel[:, 0, 0, 1].tolist() == expect.tolist()


def _batch(n_clouds: int = 2, n: int = 512, depth: int = 5, seed: int = 0) -> OctreeBatch:
    return OctreeBatch.from_points(torch.from_numpy(synthetic_submaps(n_clouds, n, seed=seed)), depth, 2)


def test_block_shape_and_determinism() -> None:
    ob = _batch()
    n = ob.num_nodes(4)
    torch.manual_seed(0)
    x = torch.randn(n, 16)
    outs = []
    for _ in range(2):
        torch.manual_seed(1)
        blk = OctFormerBlock(16, heads=2, window=16, dilation=2, mlp_ratio=2.0, drop_path=0.0).eval()
        outs.append(blk(x, ob, 4))
    assert outs[0].shape == (n, 16)
    assert torch.equal(outs[0], outs[1])


def test_backbone_and_aggregator_shapes() -> None:
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = RetrievalModel(cfg).eval()
    ob = _batch(n_clouds=3)
    feats = model.backbone(ob)
    assert sorted(feats) == [2, 3, 4]
    for d, f in feats.items():
        assert f.shape == (ob.num_nodes(d), model.backbone.channels(d))
    agg = model.aggregator
    assert isinstance(agg, MultiScaleAggregator)
    desc = agg(feats, {d: ob.batch_id(d) for d in feats}, {d: ob.batch_counts(d) for d in feats})
    assert desc.shape == (3, 256)
    torch.testing.assert_close(desc.norm(dim=1), torch.ones(3))


def test_to_padded_batch() -> None:
    x = torch.arange(5).float().unsqueeze(1)
    out, valid = to_padded_batch(x, torch.tensor([0, 0, 0, 1, 1]), torch.tensor([3, 2]))
    assert out.squeeze(-1).tolist() == [[0, 1, 2], [3, 4, 0]]
    assert valid.tolist() == [[True, True, True], [True, True, False]]


def test_model_deterministic_and_batch_independent() -> None:
    torch.manual_seed(0)
    model = RetrievalModel(get_config("tiny")).eval()
    pts = torch.from_numpy(synthetic_submaps(3, 512, seed=4))
    with torch.inference_mode():
        a = model(pts)
        b = model(pts)
        single = torch.cat([model(pts[i : i + 1]) for i in range(3)])
    assert a.shape == (3, 256)
    assert torch.equal(a, b)
    torch.testing.assert_close(a, single, rtol=1e-4, atol=1e-5)


def test_small_config_forward_backward() -> None:
    torch.manual_seed(0)
    model = RetrievalModel(get_config("small")).train()
    out = model(torch.from_numpy(synthetic_submaps(2, 1024, seed=5)), return_patches=True)
    out.descriptor.sum().backward()
    assert out.descriptor.shape == (2, 256)
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)


@pytest.mark.slow
def test_paper_config_builds_and_runs_forward_backward() -> None:
    torch.manual_seed(0)
    cfg = get_config("paper")
    model = RetrievalModel(cfg).train()
    n = count_parameters(model)
    assert 34.0e6 < n < 35.0e6, n
    assert f"{n:,}" in describe(cfg, model)
    pts = torch.from_numpy(synthetic_submaps(2, 1024, seed=6))
    desc = model(pts)
    assert desc.shape == (2, 256)
    loss, _ = batch_hard_triplet(desc[:1], desc[1:], torch.tensor([[False]]), torch.tensor([[True]]))
    (loss + desc.sum()).backward()
    assert model.backbone.stem.inp.weight.grad is not None
    assert model.aggregator.proj.weight.grad is not None


def test_config_round_trip() -> None:
    for name in ("paper", "small", "tiny"):
        cfg = get_config(name)
        assert NetworkConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(KeyError):
        get_config("huge")


def test_batch_hard_triplet_by_hand() -> None:
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    db = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0], [-1.0, 0.0]])
    pos = torch.tensor([[True, True, False, False], [False, False, True, False]])
    d = squared_distances(q, db)
    torch.testing.assert_close(d[0], torch.tensor([0.0, 0.8, 2.0, 4.0]))
    loss, stats = batch_hard_triplet(q, db, pos, margin=0.3)
    # query 0: hardest positive 0.8, hardest negative 2.0 -> 0; query 1: 0 vs min(1.6, 2, 2) = 1.6 -> 0
    assert float(loss) == pytest.approx(0.0)
    loss, stats = batch_hard_triplet(q, db, pos, margin=1.5)
    expected = (max(0.8 - 2.0 + 1.5, 0) + max(0.0 - float(d[1, :2].min()) + 1.5, 0)) / 2
    assert float(loss) == pytest.approx(expected, abs=1e-5)
    assert stats["triplet/valid"] == 2
    assert float(total_loss(torch.tensor(1.0), torch.tensor(2.0), 0.1)) == pytest.approx(1.2)


def test_triplet_gradient_flows() -> None:
    q = torch.randn(4, 8, requires_grad=True)
    db = torch.randn(6, 8)
    pos = torch.zeros(4, 6, dtype=torch.bool)
    pos[torch.arange(4), torch.arange(4)] = True
    loss, _ = batch_hard_triplet(torch.nn.functional.normalize(q, dim=1), db, pos, margin=4.0)
    loss.backward()
    assert q.grad is not None and q.grad.abs().sum() > 0


def test_embedder_save_load_same_embeddings(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = get_config("tiny")
    model = RetrievalModel(cfg)
    h1 = save_model(model, cfg, tmp_path / "m1.safetensors", {"trained_on": "nothing"})
    emb = Embedder.load(tmp_path / "m1.safetensors", device="cpu")
    assert emb.model_hash == h1 and emb.name == "m1" and emb.config == cfg
    assert emb.card["trained_on"] == "nothing" and emb.card["parameters"] == count_parameters(model)
    pts = synthetic_submaps(3, 512, seed=7)
    direct = Embedder(model, cfg, "direct", device="cpu").embed(pts)
    loaded = emb.embed(pts, batch_size=2)
    assert loaded.dtype == np.float32 and loaded.shape == (3, 256)
    np.testing.assert_allclose(loaded, direct, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(loaded, axis=1), 1.0, rtol=1e-5)
    torch.manual_seed(1)
    h2 = save_model(RetrievalModel(cfg), cfg, tmp_path / "m2.safetensors", {})
    assert h2 != h1
    emb.check_compatible(h1)
    with pytest.raises(ValueError):
        emb.check_compatible(h2)
    assert emb.embed(np.zeros((0, 512, 3), np.float32)).shape == (0, 256)
    assert emb.dim == emb.descriptor_dim == 256
    assert load_any("scancontext").name == "scancontext"
    assert load_any(tmp_path / "m1.safetensors", device="cpu").model_hash == h1
    assert save_model(model, cfg, tmp_path / "again.safetensors", {}) == h1


def test_saved_weights_bytes_do_not_depend_on_header_key_order(tmp_path: Path) -> None:
    """The safetensors writer orders the metadata keys at random (per process): save_model rewrites the
    header canonically, so the same weights always hash the same."""
    import json
    import struct

    from model.embed import _canonical_header

    torch.manual_seed(0)
    cfg = get_config("tiny")
    path = tmp_path / "m.safetensors"
    save_model(RetrievalModel(cfg), cfg, path, {})
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    variants = []
    for order in (sorted, lambda keys: sorted(keys, reverse=True)):
        h = {k: header[k] for k in order(header)}
        h["__metadata__"] = {k: header["__metadata__"][k] for k in order(header["__metadata__"])}
        text = json.dumps(h).encode()
        text += b" " * (-len(text) % 8)
        p = tmp_path / f"{len(variants)}.safetensors"
        p.write_bytes(struct.pack("<Q", len(text)) + text + raw[8 + n :])
        _canonical_header(p)
        variants.append(p.read_bytes())
    assert variants[0] == variants[1] == raw
    assert Embedder.load(path, device="cpu").config == cfg


@pytest.mark.parametrize("kind", ["handcrafted", "network"])
@pytest.mark.parametrize("cloud", [np.zeros((4096, 3), np.float32), np.full((1, 16, 3), np.nan, np.float32),
                                   np.full((1, 16, 3), np.inf, np.float32), np.full((1, 16, 3), 5.0, np.float32),
                                   np.full((1, 16, 3), 30.0, np.float32)], ids=["2d", "nan", "inf", "x5", "x30"])
def test_embedders_refuse_clouds_outside_the_contract(kind: str, cloud: np.ndarray, tmp_path: Path) -> None:
    """Both embedders refuse what :mod:`model.contract` does not allow: (N, 3) without a batch axis,
    non-finite coordinates, coordinates outside [-1, 1]."""
    from model.handcrafted import HandcraftedEmbedder

    if kind == "handcrafted":
        emb = HandcraftedEmbedder()
    else:
        cfg = get_config("tiny")
        save_model(RetrievalModel(cfg), cfg, tmp_path / "m.safetensors", {})
        emb = Embedder.load(str(tmp_path / "m.safetensors"), device="cpu")
    with pytest.raises(InvalidPointCloud):
        emb.embed(cloud)


def test_embedder_refuses_tampered_weights(tmp_path: Path) -> None:
    cfg = get_config("tiny")
    torch.manual_seed(0)
    save_model(RetrievalModel(cfg), cfg, tmp_path / "m.safetensors", {})
    raw = bytearray((tmp_path / "m.safetensors").read_bytes())
    raw[-1] ^= 0xFF
    (tmp_path / "m.safetensors").write_bytes(bytes(raw))
    with pytest.raises(ValueError):
        Embedder.load(tmp_path / "m.safetensors")
    with pytest.raises(FileNotFoundError):
        Embedder.load("no-such-shipped-model")
