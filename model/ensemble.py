"""Build an ensemble model from trained networks (``agloc model ensemble``; the network:
:mod:`model.network.ensemble`).

The members are loaded as they are (weights and cards untouched); the projection that brings their
concatenated descriptors back to the contract's 256 values is fitted on a seeded sample of the data
set's **training** submaps (aerial and ground, the ground ones under seeded random headings as the
evaluation rotates its queries), never on an evaluation set. The result is an ordinary model
(``<out>.safetensors`` + card) that ``agloc eval``, ``agloc index`` and the service load by path or,
under ``model/weights/``, by name. Its card records each member's name, hash, training block and
selection text, and how the projection was fitted (data set, sample, seed, the variance it keeps).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat

from model.campus3d import Campus3D, SubmapRecord
from model.contract import DESCRIPTOR_DIM
from model.embed import Embedder, save_model
from model.network.config import NetworkConfig
from model.network.ensemble import EnsembleNetwork, fit_projection
from model.train import rotate_batch

MEMBER_CARD_KEYS: tuple[str, ...] = ("name", "model_hash", "parameters", "training", "selected")
"""What an ensemble's card keeps of each member's card (under ``members``)."""


class EnsembleConfig(BaseModel):
    """How ``agloc model ensemble`` builds an ensemble (its options)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field("polar_ensemble", min_length=1, description="the model's name (card and config)")
    sample: int = Field(3000, ge=1, description="training submaps of each kind (aerial, ground) the projection "
                        "is fitted on (fewer when the data set has fewer)")
    seed: int = Field(0, ge=0, description="seed of the sample and of the ground submaps' headings")
    descriptor_dim: int = Field(DESCRIPTOR_DIM, ge=1, description="size of the ensemble's descriptor")
    member_weights: tuple[PositiveFloat, ...] | None = Field(None, description="one weight per member (the inner "
                                                             "product is the weighted mean of the members' cosines); "
                                                             "None: all equal")


def block_scales(weights: tuple[float, ...] | None, member_dims: list[int]) -> np.ndarray:
    """``(sum(member_dims),)`` float32 factors that turn :meth:`EnsembleNetwork.concatenated` (each member
    ``f_i / sqrt(n)``) into the weighted concatenation ``sqrt(w_i n / W) f_i / sqrt(n)``, ``W = sum(w)``: its
    inner product is ``sum(w_i cos_i) / W``. All ones for equal (or no) weights."""
    n = len(member_dims)
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    if len(w) != n:
        raise ValueError(f"{len(w)} member weights for {n} members")
    return np.repeat(np.sqrt(w * n / w.sum()), member_dims).astype(np.float32)


def training_sample(data_root: str | Path, n: int, seed: int) -> tuple[np.ndarray, int, int]:
    """``(K, 4096, 3)`` float32 training submaps of ``data_root``: up to ``n`` aerial and ``n`` ground ones, drawn
    without replacement with ``seed``, the ground ones rotated by seeded random yaws; and the two counts."""
    ds = Campus3D(data_root)
    rng = np.random.default_rng([seed, 4241])

    def draw(records: list[SubmapRecord]) -> list[SubmapRecord]:
        idx = np.sort(rng.choice(len(records), min(n, len(records)), replace=False)) if records else []
        return [records[i] for i in idx]

    aerial, ground = draw(ds.train_database), draw(ds.train_queries)
    if not aerial or not ground:
        raise ValueError(f"{data_root}: the projection needs training submaps of both kinds "
                         f"({len(ds.train_database)} aerial, {len(ds.train_queries)} ground)")
    a = np.stack([Campus3D.load(r) for r in aerial])
    g = rotate_batch(np.stack([Campus3D.load(r) for r in ground]), seed)[0]
    return np.concatenate([a, g]), len(aerial), len(ground)


def _load_members(members: list[str | Path]) -> list[Embedder]:
    embedders = [Embedder.load(m, device="cpu") for m in members]
    if len(embedders) < 2:
        raise ValueError(f"an ensemble needs at least 2 members, got {len(embedders)}")
    hashes = [e.model_hash for e in embedders]
    if len(set(hashes)) != len(hashes):
        raise ValueError("the same weights are named twice among the members")
    nested = [str(m) for m, e in zip(members, embedders, strict=True) if e.config.members]
    if nested:
        raise ValueError(f"members cannot be ensembles: {', '.join(nested)}")
    return embedders


def concatenated_descriptors(net: EnsembleNetwork, points: np.ndarray, batch: int = 64) -> np.ndarray:
    """``(K, N, 3)`` -> ``(K, n * D)`` float32: :meth:`EnsembleNetwork.concatenated` in batches."""
    with torch.inference_mode():
        parts = [net.concatenated(torch.from_numpy(points[i : i + batch])).numpy()
                 for i in range(0, len(points), batch)]
    return np.concatenate(parts)


def build_ensemble(members: list[str | Path], data_root: str | Path, out: str | Path,
                   config: EnsembleConfig | None = None, command: str = "") -> dict[str, Any]:
    """Load ``members`` (names or weights paths), fit the projection on ``data_root``'s training submaps, write
    ``out`` (``.safetensors`` + card); returns the card's ``ensemble`` block with the model hash."""
    config = config or EnsembleConfig()
    t0 = time.time()
    embedders = _load_members(members)
    net = EnsembleNetwork([e.model for e in embedders], [e.descriptor_dim for e in embedders],
                          config.descriptor_dim).eval()
    scales = block_scales(config.member_weights, [e.descriptor_dim for e in embedders])
    points, n_aerial, n_ground = training_sample(data_root, config.sample, config.seed)
    projection, share = fit_projection(concatenated_descriptors(net, points) * scales, config.descriptor_dim)
    net.projection.copy_(torch.from_numpy(projection * scales))  # P_w applied to the weighted concatenation
    network = NetworkConfig(name=config.name, octree_depth=0, full_depth=0, stem_channels=(), stages=(),
                            feature_depths=(), descriptor_dim=config.descriptor_dim,
                            members=tuple(e.config for e in embedders))
    block = {"command": command, "members": [str(m) for m in members], "data": str(data_root),
             "sample_aerial": n_aerial, "sample_ground": n_ground, "seed": config.seed,
             "projection": f"{config.descriptor_dim} leading principal directions of the concatenated descriptors",
             "variance_kept": round(share, 4), "wall_s": round(time.time() - t0, 1)}
    if config.member_weights is not None:
        block["member_weights"] = [float(w) for w in config.member_weights]
    if network.query_rotations > 1:
        block["query_rotations"] = network.query_rotations
    card: dict[str, Any] = {"name": config.name, "ensemble": block,
                            "members": [{k: e.card.get(k) for k in MEMBER_CARD_KEYS} | {"source": str(m)}
                                        for m, e in zip(members, embedders, strict=True)]}
    with_pose = [e for e in embedders if "pose" in (e.card.get("calibration") or {})]
    if with_pose:  # the registration's thresholds do not depend on the descriptors
        cal = with_pose[0].card["calibration"]
        card["calibration"] = {"pose": cal["pose"], "pose_note": f"carried over from the member {with_pose[0].name}'s "
                               f"card: {cal.get('pose_note', 'measured by agloc eval-pose')}"}
    digest = save_model(net, network, out, card)
    return block | {"model_hash": digest, "weights": str(Path(out).with_suffix(".safetensors"))}
