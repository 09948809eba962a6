"""Training loop: a tiny run lowers the loss; checkpoint + resume equals an uninterrupted run."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch
from tiny_dataset import make_tiny_dataset


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tinyds") / "ds")


# the run controls of every test run (not part of the TrainConfig)
RUN = {"device": "cpu", "progress": False, "num_threads": 1}


def _cfg(**over: object):  # noqa: ANN202
    """A tiny run's :class:`model.train.TrainConfig` with ``over`` replacing fields."""
    from model.train import TrainConfig

    base = dict(network="tiny", seed=3, batch_queries=4, lr=2e-3, max_steps_per_epoch=2, val_queries=3,
                val_database=8)
    return TrainConfig(**(base | over))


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


def test_yaw_span_limits_the_training_rotation() -> None:
    """``yaw_span_deg`` 360 draws the yaw as before (uniform over the circle, the same random stream); a smaller
    span keeps it within ±span/2 of north."""
    from model.train import augment, rotate_z

    p = np.random.default_rng(0).uniform(-0.5, 0.5, (512, 3)).astype(np.float32)
    off = dict(jitter_sigma=0, dropout_max=0)
    full = augment(p, np.random.default_rng(3), **off)
    rng = np.random.default_rng(3)
    assert np.array_equal(full, np.clip(rotate_z(p, float(rng.uniform(0.0, 2.0 * np.pi)), rng), -1, 1))
    for seed in range(20):
        q = augment(p, np.random.default_rng(seed), yaw_span_deg=22.5, **off)
        yaw = np.arctan2(q[0, 1], q[0, 0]) - np.arctan2(p[0, 1], p[0, 0])
        assert abs(np.degrees(np.angle(np.exp(1j * yaw)))) <= 11.25 + 1e-4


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
    cfg = _cfg(batch_queries=12, max_steps_per_epoch=1, epochs=6, ssl=True,
               augmentation={"rotate": False, "jitter_sigma": 0.0, "dropout_max": 0.0})
    s = train(tiny_root, tmp_path / "run", cfg, **RUN)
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
    from model.train import CHECKPOINT, load_checkpoint_model, load_train_config, train

    cfg = _cfg(epochs=2, ssl=True, nce_weight=1.0)
    train(tiny_root, tmp_path / "full", cfg, **RUN)
    part = train(tiny_root, tmp_path / "split", cfg, stop_after_epochs=1, **RUN)
    assert not part["finished"] and part["epochs_done"] == 1
    ck = torch.load(tmp_path / "split" / CHECKPOINT, weights_only=True)
    assert ck["epoch"] == 1
    assert load_train_config(tmp_path / "split") == cfg and part["train_config"] == cfg.model_dump(mode="json")
    done = train(tiny_root, tmp_path / "split", cfg, resume=True, **RUN)
    assert done["finished"] and done["global_step"] == 4
    a, _, cka = load_checkpoint_model(tmp_path / "full" / CHECKPOINT)
    b, _, ckb = load_checkpoint_model(tmp_path / "split" / CHECKPOINT)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    for k in cka["state"]:
        assert torch.equal(cka["state"][k], ckb["state"][k]), k
    with pytest.raises(ValueError, match="different run"):
        train(tiny_root, tmp_path / "split", _cfg(epochs=3, ssl=True, nce_weight=1.0), resume=True, **RUN)
    # a field the old hyper-parameter check did not compare: the checkpoint's TrainConfig catches it
    with pytest.raises(ValueError, match="different run: weight_decay"):
        train(tiny_root, tmp_path / "split", cfg.model_copy(update={"weight_decay": 0.0}), resume=True, **RUN)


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
    from model.runtime import threads
    from model.train import train

    with threads(2):  # train(num_threads=1) sets 1 for the run and puts 2 back
        s = train(tiny_root, tmp_path / "nossl", _cfg(epochs=1, ssl=False, nce_weight=0.0), **RUN)
        assert torch.get_num_threads() == 2
    assert s["hparams"]["num_threads"] == 1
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


def _train_args(*argv: str) -> object:
    import argparse

    from model.commands import configure_train

    p = argparse.ArgumentParser()
    configure_train(p)
    return p.parse_args(["DATA", "--out", "OUT", *argv])


def test_cli_builds_the_api_config() -> None:
    from model.commands import train_config_from_args
    from model.train import TrainConfig

    assert train_config_from_args(_train_args()) == TrainConfig()  # the CLI's defaults are the config's
    args = _train_args("--config", "tiny", "--epochs", "3", "--steps-per-epoch", "5", "--seed", "7", "--no-ssl",
                       "--batch-queries", "6", "--lr", "1e-3", "--nce-weight", "0", "--nce-temperature", "0.05",
                       "--loss", "ms", "--hard-negatives", "2", "--init", "small", "--positive-radius", "20",
                       "--negative-radius", "50", "--occlusion", "0.25", "--field-of-view", "0.5")
    want = TrainConfig(network="tiny", epochs=3, max_steps_per_epoch=5, seed=7, ssl=False, batch_queries=6, lr=1e-3,
                       nce_weight=0.0, nce_temperature=0.05, global_loss="ms", hard_negatives=2, init="small",
                       positive_radius_m=20.0, negative_radius_m=50.0,
                       augmentation={"occlusion": 0.25, "field_of_view": 0.5})
    assert train_config_from_args(args) == want
    for bad in (["--threads", "0"], ["--stop-after=-1"]):  # run controls: argparse rejects them
        with pytest.raises(SystemExit):
            _train_args(*bad)


@pytest.mark.parametrize(("argv", "message"), [
    (["--lr=-1e-4"], "--lr: Input should be greater than or equal to 0"),
    (["--epochs", "0"], "--epochs: Input should be greater than or equal to 1"),
    (["--steps-per-epoch", "0"], "--steps-per-epoch: Input should be greater than or equal to 1"),
    (["--batch-queries", "1"], "--batch-queries: Input should be greater than or equal to 2"),
    (["--nce-temperature", "0"], "--nce-temperature: Input should be greater than 0"),
    (["--lr", "nan"], "--lr: Input should be a finite number"),
    (["--occlusion", "1.5"], "--occlusion: Input should be less than or equal to 1"),
    (["--field-of-view=-0.1"], "--field-of-view: Input should be greater than or equal to 0"),
    (["--yaw-span", "0"], "--yaw-span: Input should be greater than 0"),
    (["--config", "polar"], "error: Value error, the polar network has no patch features"),
    (["--positive-radius", "60", "--negative-radius", "30"], "error: Value error, negative_radius_m is less"),
])
def test_cli_rejects_invalid_options(argv: list[str], message: str, capsys: pytest.CaptureFixture[str],
                                     tmp_path: Path) -> None:
    from model.commands import run_train

    args = _train_args(*argv)
    args.out = str(tmp_path / "run")
    assert run_train(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing written, no data read


@pytest.mark.parametrize(("field", "value", "message"), [
    ("epochs", 0, "greater than or equal to 1"),
    ("batch_queries", 1, "greater than or equal to 2"),
    ("lr", -0.1, "greater than or equal to 0"),
    ("lr", float("inf"), "finite number"),
    ("weight_decay", -1e-4, "greater than or equal to 0"),
    ("grad_clip", -1.0, "greater than or equal to 0"),
    ("nce_temperature", 0.0, "greater than 0"),
    ("seed", -1, "greater than or equal to 0"),
    ("hard_negatives", -1, "greater than or equal to 0"),
    ("val_database", 0, "greater than or equal to 1"),
    ("max_steps_per_epoch", 0, "greater than or equal to 1"),
    ("epochs", 2.5, "fractional part"),
    ("network", "huge", "unknown network preset 'huge'; known: paper, polar, polar_oriented, polar_rings8, polar_spectrum, small, tiny"),
    ("global_loss", "arcface", "'triplet' or 'ms'"),
    ("augmentation", {"dropout_max": 1.0}, "less than 1"),
    ("augmentation", {"jiter_sigma": 0.0}, "Extra inputs are not permitted"),
    ("epoch", 3, "Extra inputs are not permitted"),  # a misspelt field is an error, not ignored
])
def test_train_config_rejects_bad_values(field: str, value: object, message: str) -> None:
    from pydantic import ValidationError

    from model.train import TrainConfig

    with pytest.raises(ValidationError, match=field) as exc:
        TrainConfig(**{field: value})
    assert message in str(exc.value)


def test_train_config_is_frozen_and_round_trips(tmp_path: Path) -> None:
    from pydantic import ValidationError

    from model.train import TRAIN_CONFIG_FILE, TrainConfig, load_train_config, train, write_train_config

    cfg = TrainConfig(network="tiny", init=tmp_path / "w.safetensors", augmentation={"rotate": False})
    assert cfg.init == str(tmp_path / "w.safetensors") and cfg.augmentation.rotate is False
    with pytest.raises(ValidationError, match="frozen"):
        cfg.epochs = 3  # type: ignore[misc]
    write_train_config(cfg, tmp_path)
    assert load_train_config(tmp_path) == cfg
    d = json.loads((tmp_path / TRAIN_CONFIG_FILE).read_text())
    (tmp_path / TRAIN_CONFIG_FILE).write_text(json.dumps(d | {"format": "agloc-train-config-v0"}))
    with pytest.raises(ValueError, match="not an agloc-train-config-v1 file"):
        load_train_config(tmp_path)
    with pytest.raises(TypeError, match="TrainConfig"):
        train(tmp_path, tmp_path / "run", {"network": "tiny"})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="stop_after_epochs"):
        train(tmp_path, tmp_path / "run", cfg, stop_after_epochs=0)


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

    kw = {"nce_weight": 0.0, "global_loss": "ms", "hard_negatives": 3, "ssl": False, "epochs": 2}
    full = train(tiny_root, tmp_path / "full", _cfg(**kw), **RUN)
    assert full["hparams"]["global_loss"].startswith("multi-similarity") and full["hparams"]["hard_negatives"] == 3
    train(tiny_root, tmp_path / "split", _cfg(**kw), stop_after_epochs=1, **RUN)
    train(tiny_root, tmp_path / "split", _cfg(**kw), resume=True, **RUN)
    a = torch.load(tmp_path / "full" / CHECKPOINT, weights_only=True)
    b = torch.load(tmp_path / "split" / CHECKPOINT, weights_only=True)
    assert bool(a["bank_seen"].any()) and torch.equal(a["bank"], b["bank"])
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k
    assert "val/erank_db" in full["history"][-1] and "val/ar20" in full["history"][-1]
    with pytest.raises(ValueError, match="different run"):
        train(tiny_root, tmp_path / "split", _cfg(**(kw | {"global_loss": "triplet"})), resume=True, **RUN)


def test_init_from_weights(tiny_root: Path, tmp_path: Path) -> None:
    from model.embed import Embedder
    from model.train import train

    first = train(tiny_root, tmp_path / "a", _cfg(epochs=1, ssl=False), **RUN)
    # zero steps of training after the init: the weights must be the init's, not the seed's
    kw = {"lr": 0.0, "seed": 99, "epochs": 1, "ssl": False}
    s = train(tiny_root, tmp_path / "b", _cfg(init=first["weights"], **kw), **RUN)
    assert s["hparams"]["init"].startswith(first["weights"])
    a = dict(Embedder.load(first["weights"], device="cpu").model.named_parameters())
    b = dict(Embedder.load(s["weights"], device="cpu").model.named_parameters())  # (norm statistics move)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert train(tiny_root, tmp_path / "c", _cfg(**kw), **RUN)["model_hash"] != s["model_hash"]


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


def test_occlusion_removes_one_wedge() -> None:
    from model.train import augment, occlude_wedge

    p = np.random.default_rng(4).uniform(-1, 1, (4096, 3)).astype(np.float32)
    out = occlude_wedge(p, np.random.default_rng(0))
    assert out.shape == p.shape
    az = np.degrees(np.arctan2(out[:, 1], out[:, 0])) % 360
    hist = np.histogram(az, bins=36, range=(0, 360))[0]
    assert 8 <= int((hist == 0).sum()) <= 30  # a 90-300 degree wedge is empty; the rest is kept
    assert np.array_equal(out, occlude_wedge(p, np.random.default_rng(0)))
    assert np.array_equal(augment(p, np.random.default_rng(1), rotate=False, jitter_sigma=0, dropout_max=0), p)


def test_field_of_view_keeps_one_forward_cone() -> None:
    import math

    from model.train import augment, restrict_field_of_view

    p = np.random.default_rng(4).uniform(-1, 1, (4096, 3)).astype(np.float32)
    widths = []
    for seed in range(8):
        out = restrict_field_of_view(p, np.random.default_rng(seed))
        assert out.shape == p.shape and np.array_equal(out, restrict_field_of_view(p, np.random.default_rng(seed)))
        # the cone of the documented draws: azimuth, half width 20-120 degrees, apex 0-0.8 behind the centre
        r = np.random.default_rng(seed)
        az, half, behind = r.uniform(0, 2 * math.pi), math.radians(r.uniform(20, 120)), r.uniform(0, 0.8)
        widths.append(math.degrees(2 * half))
        u = np.array([math.cos(az), math.sin(az)])
        rel = p[:, :2] + behind * u
        inside = rel @ u > np.linalg.norm(rel, axis=1) * math.cos(half)
        kept = {tuple(x) for x in out}
        assert kept == {tuple(x) for x in p[inside]}  # exactly the cone's points; copies of them fill the rest
    assert min(widths) < 120 < max(widths)
    aug = augment(p, np.random.default_rng(1), rotate=False, jitter_sigma=0, dropout_max=0, field_of_view=1.0)
    assert len(np.unique(aug, axis=0)) < len(p)
    assert np.array_equal(augment(p, np.random.default_rng(1), rotate=False, jitter_sigma=0, dropout_max=0), p)


def test_polar_training_run(tiny_root: Path, tmp_path: Path) -> None:
    from pydantic import ValidationError

    from model.embed import Embedder
    from model.train import train

    with pytest.raises(ValidationError, match="no patch features"):
        _cfg(network="polar", ssl=True)
    cfg = _cfg(network="polar", ssl=False, epochs=2, positive_radius_m=60.0, negative_radius_m=120.0,
               augmentation={"occlusion": 0.5, "field_of_view": 0.5})
    s = train(tiny_root, tmp_path / "polar", cfg, **RUN)
    assert s["finished"] and s["global_step"] == 4
    assert "< 60 m" in s["hparams"]["mining"] and ">= 120 m" in s["hparams"]["mining"]
    emb = Embedder.load(tmp_path / "polar" / "final.safetensors", device="cpu")
    assert emb.config.polar is not None and emb.model_hash == s["model_hash"]
    # stopped after one epoch and resumed: the same weights, byte for byte
    train(tiny_root, tmp_path / "split", cfg, stop_after_epochs=1, **RUN)
    assert train(tiny_root, tmp_path / "split", cfg, resume=True, **RUN)["model_hash"] == s["model_hash"]
    # continued from the weights in a later run (--init): the config name must match
    more = train(tiny_root, tmp_path / "more", cfg.model_copy(update={"init": s["weights"]}), **RUN)
    assert more["finished"] and more["model_hash"] != s["model_hash"]
    with pytest.raises(ValueError, match="config 'polar', this run trains 'tiny'"):
        train(tiny_root, tmp_path / "bad", cfg.model_copy(update={"init": s["weights"], "network": "tiny"}), **RUN)
    with pytest.raises(ValidationError, match="negative_radius_m is less"):
        _cfg(network="polar", ssl=False, positive_radius_m=60.0, negative_radius_m=30.0)
