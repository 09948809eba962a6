"""Training loop of the retrieval network (``agloc train``): ground queries vs aerial submaps.

Data: a CS-Campus3D-layout data set (:class:`model.campus3d.Campus3D`; the synthetic cities'
``agloc dataset`` output or the real CS-Campus3D). Every ``.bin`` is read once into float32 arrays.

Per step (``batch_queries = B``): ``B`` ground queries (without replacement from a per-epoch
permutation of the ground submaps that have an aerial positive), one random aerial positive each
(centre distance < 100 m, same city); the ``B`` aerial submaps form the batch database. The
``(B, B)`` positive mask is "same city and < ``positive_radius``", the negative mask "other city or
>= ``negative_radius``" (200 m; the band between is ignored). Loss (:func:`objective_step`): the
paper's batch-hard triplet (margin 0.3) + ``nce_weight`` x a symmetric in-batch InfoNCE (tau 0.1)
+ 0.1 x patch-level SSL with the EMA teacher (the parts of
:class:`model.network.objective.TrainingObjective`); ``ssl=False`` drops the SSL term (the ablation;
the SSL heads and the teacher are not built). Why the InfoNCE term: with the triplet alone
(``nce_weight=0``, exactly ``TrainingObjective``) both the SSL and the no-SSL runs on the synthetic
cities collapsed (every descriptor to one point, loss = margin, squared distances ~5e-4) within ~40
steps at lr 5e-4 and ~100 steps at 1e-4; InfoNCE costs ``log B`` at collapse, so it cannot.
``global_loss="ms"`` (``agloc train --loss ms``) replaces the triplet by the multi-similarity loss
(:func:`model.network.losses.multi_similarity`), which at collapse mines every negative and pushes it
with weight ``~exp(beta (1 - base))``, so it needs no InfoNCE crutch (``--nce-weight 0``).
``hard_negatives = H`` adds ``H`` aerial submaps per step that are negatives of every query of the batch
(other city or ``>= negative_radius``), chosen among those whose last descriptor (a per-submap bank,
updated from every batch, saved in the checkpoint) is most similar to the batch's positives: the
geographically distant look-alikes the in-batch database rarely contains. Logged per epoch: the quick
validation's AR@20 and the effective rank (``exp`` of the entropy of the normalised singular values) of
its query and database descriptors.

Augmentation (ground and aerial, independently): rotation about z by a uniform random yaw (the
service receives scans in the sensor frame with unknown heading, so the model must be heading
invariant; a network that is not, ``polar_oriented``, draws it within ``augmentation.yaw_span_deg`` of
north and is queried under test-time rotations); after the rotation the square's corners leave ``[-1, 1]^2`` and are replaced by copies
of the points inside, i.e. a square crop in the rotated frame, as the service crops a scan in its
sensor frame; Gaussian jitter (sigma 0.005 = 0.25 m, clipped at 0.02); point dropout (a random
fraction up to 20 % of the points replaced by copies of the kept ones, N stays 4096); for ground
submaps only and with probability ``augmentation.occlusion`` (default 0), the loss of one azimuth wedge
of 90 to 300 degrees (:func:`occlude_wedge`): a blind side, or the forward cone of a solid-state scanner;
with probability ``augmentation.field_of_view`` (default 0), only what a forward-looking scanner sees while
walking (:func:`restrict_field_of_view`): the points inside a cone 40 to 240 degrees wide whose apex lies 0 to
40 m behind the centre.

Radii: the positives and negatives use the data set's radii (``build.json``: 100 m / 200 m for ``agloc
dataset``) unless ``positive_radius_m`` / ``negative_radius_m`` set training's own; a positive 100 m
away shares little of the query's 100 m square, so a tighter radius (e.g. 20 m, negatives from 50 m)
teaches the geometry rather than the neighbourhood.

Optimiser: AdamW (lr 5e-4, weight decay 1e-4), linear warm-up over the first 3 % of the steps then
cosine decay to 0, gradient-norm clip 1.0. Teacher EMA: ``TrainingObjective.update_teacher(epoch)``
after every step, with the warm-up (teacher = copy of the student) scaled to the run: the paper's 20
of 300 epochs, i.e. ``round(epochs / 15)`` epochs (at least 1).

Determinism and resume: the model is initialised from ``torch.manual_seed(seed)``; epoch ``e`` uses
``numpy.random.default_rng([seed, e])`` for sampling and augmentation and
``torch.manual_seed(seed * 100003 + e)``, and the learning rate is a function of the global step, so
resuming from ``out_dir/checkpoint.pt`` (written atomically at every epoch end: model, SSL heads,
teacher, SSL centres, optimiser, epoch, step, history) gives the same weights as an uninterrupted run.
An "epoch" is one pass over the permuted ground queries, or ``max_steps_per_epoch`` steps if fewer.

Parameters: a :class:`TrainConfig` (pydantic, validated; the ``agloc train`` options build one), whose field
names the text above uses (``ssl``, ``nce_weight``, ``global_loss``, ``hard_negatives``, ...); how a call runs
(device, threads, progress, resume, stop) are :func:`train`'s keyword arguments.

Outputs in ``out_dir``: ``train_config.json`` (the :class:`TrainConfig`, versioned), ``log.jsonl`` (one line per step: losses, triplet distances, teacher entropy,
lr, seconds), ``epochs.jsonl`` (per epoch: mean losses, quick validation), ``checkpoint.pt``,
``best.safetensors`` (best quick-validation AR@1) and ``final.safetensors`` with their JSON cards.
Quick validation: AR@1 / AR@5 of ``val_queries`` within-city test queries (rotated by seeded random
yaws) against a ``val_database``-sized subset of that city's aerial submaps (their positives plus
random others) — a progress monitor only (a subset database inflates recall); the held-out city is
never looked at during training.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TextIO

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from model.campus3d import Campus3D, SubmapRecord, read_build
from model.contract import POSITIVE_RADIUS_M
from model.network.config import CONFIGS, NetworkConfig, get_config
from model.network.losses import batch_hard_triplet, effective_rank, multi_similarity
from model.network.model import RetrievalModel, build_network
from model.preprocess import rotate_z
from model.runtime import threads

if TYPE_CHECKING:
    from model.network.objective import TrainingObjective

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_FORMAT = "agloc-train-checkpoint-v1"

AUGMENTATION: dict[str, Any] = {
    "rotate_z": "uniform yaw in [0, 2 pi), ground and aerial independently; corners outside [-1,1]^2 "
    "replaced by copies of inside points (square crop in the rotated frame)",
    "jitter_sigma": 0.005,
    "jitter_clip": 0.02,
    "dropout_max": 0.2,
}

TRAIN_CONFIG_FILE = "train_config.json"
TRAIN_CONFIG_FORMAT = "agloc-train-config-v1"
"""``train_config.json`` (in the run folder) is ``{"format": TRAIN_CONFIG_FORMAT, **TrainConfig}``; the version
is bumped when a field changes meaning (:func:`load_train_config` refuses another version)."""


# --------------------------------------------------------------------------------------- config


class Augmentation(BaseModel):
    """Training augmentation (:func:`augment`), drawn for ground and aerial submaps independently. Lengths in
    the normalised submap frame (``[-1, 1]``, i.e. 1 = 50 m of a 100 m submap)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    rotate: bool = Field(True, description="rotate about z by a uniform random yaw in [0, 2 pi), then crop the "
                         "square (the corners outside [-1, 1]^2 replaced by copies of inside points)")
    yaw_span_deg: float = Field(360.0, gt=0, le=360, description="with rotate: the yaw is uniform over this span "
                                "centred on 0, degrees (360: the full circle; less for a network that is not "
                                "heading invariant, whose queries the test-time rotations bring within half a "
                                "step of north)")
    jitter_sigma: float = Field(0.005, ge=0, description="Gaussian jitter sigma, normalised units (0.005 = 0.25 m; "
                                "0 = none)")
    jitter_clip: float = Field(0.02, ge=0, description="jitter clipped at +-this, normalised units (0.02 = 1 m)")
    dropout_max: float = Field(0.2, ge=0, lt=1, description="point dropout: a uniform random fraction in [0, this) "
                               "of the points replaced by copies of the kept ones (0 = none)")
    occlusion: float = Field(0.0, ge=0, le=1, description="ground submaps only: probability of losing the points "
                             "of one random azimuth wedge of 90 to 300 degrees about the centre (a blind side, a "
                             "solid-state scanner's forward cone), replaced by copies of the others (0 = never)")
    field_of_view: float = Field(0.0, ge=0, le=1, description="ground submaps only: probability of keeping only "
                                 "the points inside a random cone 40 to 240 degrees wide with its apex 0 to 40 m "
                                 "behind the centre (a forward-looking scanner swept along a walk), replaced by "
                                 "copies of the others (0 = never)")


class TrainConfig(BaseModel):
    """What one training run is (the ``agloc train`` options): network, schedule, optimiser, losses,
    augmentation, quick validation. Resuming needs the same config (the checkpoint holds it). How a call runs
    (``device``, ``num_threads``, ``progress``, ``resume``, ``stop_after_epochs``) are :func:`train`'s keyword
    arguments, not part of it. Written to ``<run>/train_config.json`` (:data:`TRAIN_CONFIG_FORMAT`)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    network: str = Field("small", description="network preset (model.network.config.CONFIGS: paper, small, tiny, polar, polar_spectrum, polar_rings8, polar_oriented)")
    epochs: int = Field(10, ge=1, description="epochs of the schedule (learning-rate decay and SSL teacher warm-up)")
    max_steps_per_epoch: int | None = Field(None, ge=1, description="cap on steps per epoch (None: one pass over "
                                            "the ground queries with an aerial positive)")
    seed: int = Field(0, ge=0, description="seed of the initial weights, sampling and augmentation")
    ssl: bool = Field(True, description="add the patch-level SSL term with the EMA teacher (False: the ablation)")
    batch_queries: int = Field(8, ge=2, description="ground queries per step (+ one aerial positive each; "
                               "at least 2 so the in-batch database holds a negative)")
    lr: float = Field(5e-4, ge=0, description="peak AdamW learning rate, per step (0 keeps the initial weights)")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW decoupled weight decay")
    grad_clip: float = Field(1.0, ge=0, description="gradient L2-norm clip (0 = no clipping)")
    nce_weight: float = Field(1.0, ge=0, description="weight of the in-batch symmetric InfoNCE term (0 = none)")
    nce_temperature: float = Field(0.1, gt=0, description="InfoNCE temperature (cosine similarity units)")
    global_loss: Literal["triplet", "ms"] = Field("triplet", description="scene-level loss: the paper's "
                                                  "batch-hard triplet or multi-similarity")
    ms_alpha: float = Field(2.0, gt=0, description="multi-similarity positive scale")
    ms_beta: float = Field(50.0, gt=0, description="multi-similarity negative scale")
    ms_base: float = Field(0.5, ge=-1, le=1, description="multi-similarity base (cosine similarity)")
    ms_eps: float = Field(0.1, ge=0, description="multi-similarity mining margin (cosine similarity)")
    hard_negatives: int = Field(0, ge=0, description="extra aerial submaps per step, negatives of every query, "
                                "mined from the descriptor bank")
    positive_radius_m: float | None = Field(None, gt=0, description="m: same-city aerial submaps closer than this "
                                            "are a ground query's training positives (None: the data set's "
                                            "positive_radius, build.json, 100 m by default)")
    negative_radius_m: float | None = Field(None, gt=0, description="m: same-city aerial submaps at least this far "
                                            "are negatives (None: the data set's negative_radius, 200 m by default)")
    augmentation: Augmentation = Field(default_factory=Augmentation, description="training augmentation")
    init: str | None = Field(None, description="initial weights (shipped name or .safetensors path of the same "
                             "network; None: the seed's random init)")
    val_queries: int = Field(32, ge=0, description="quick-validation queries per epoch (0 = no quick validation)")
    val_database: int = Field(320, ge=1, description="quick-validation database size (submaps)")

    @field_validator("network")
    @classmethod
    def _known_network(cls, v: str) -> str:
        if v not in CONFIGS:
            raise ValueError(f"unknown network preset {v!r}; known: {', '.join(sorted(CONFIGS))}")
        return v

    @field_validator("init", mode="before")
    @classmethod
    def _path_as_text(cls, v: Any) -> Any:
        """Accept a path as well as a string."""
        return os.fspath(v) if isinstance(v, os.PathLike) else v

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        if self.ssl and get_config(self.network).polar is not None:
            raise ValueError(f"the {self.network} network has no patch features for the SSL term; train it "
                             "without SSL (--no-ssl)")
        if self.positive_radius_m and self.negative_radius_m and self.negative_radius_m < self.positive_radius_m:
            raise ValueError("negative_radius_m is less than positive_radius_m (a pair would be both)")
        return self

    def global_loss_fn(self) -> GlobalLoss:
        """The :class:`GlobalLoss` of this config."""
        return GlobalLoss(kind=self.global_loss, ms_alpha=self.ms_alpha, ms_beta=self.ms_beta, ms_base=self.ms_base,
                          ms_eps=self.ms_eps)

    def network_config(self) -> NetworkConfig:
        """The network preset with this run's schedule (epochs, SSL warm-up, lr, weight decay, batch)."""
        return dataclasses.replace(get_config(self.network), epochs=self.epochs,
                                   warmup_epochs=ssl_warmup_epochs(self.epochs), lr=self.lr,
                                   weight_decay=self.weight_decay, batch_queries=self.batch_queries)


def write_train_config(config: TrainConfig, out_dir: str | Path) -> Path:
    """Write ``out_dir/train_config.json`` (atomically); returns its path."""
    p = Path(out_dir) / TRAIN_CONFIG_FILE
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps({"format": TRAIN_CONFIG_FORMAT, **config.model_dump(mode="json")}, indent=2) + "\n")
    os.replace(tmp, p)
    return p


def load_train_config(path: str | Path) -> TrainConfig:
    """The :class:`TrainConfig` of a run folder or of a ``train_config.json`` (``ValueError`` on another
    format version; pydantic's ``ValidationError``, a ``ValueError``, on invalid fields)."""
    p = Path(path)
    p = p / TRAIN_CONFIG_FILE if p.is_dir() else p
    d = json.loads(p.read_text())
    if d.pop("format", None) != TRAIN_CONFIG_FORMAT:
        raise ValueError(f"{p}: not an {TRAIN_CONFIG_FORMAT} file")
    return TrainConfig.model_validate(d)


# ----------------------------------------------------------------------------------------- data


@dataclass
class CloudSet:
    """Preloaded submaps: ``points (K, N, 3) float32``, ``xy (K, 2) float64`` (easting, northing, m),
    ``city (K,)`` int group ids (positives/negatives only within / across a group)."""

    points: np.ndarray
    xy: np.ndarray
    city: np.ndarray


def _city_name(rec: SubmapRecord) -> str | None:
    """``<city>`` from a ``<city>_aerial`` / ``<city>_ground_<traj>`` sequence folder, else None."""
    for part in reversed(rec.path.parts[:-1]):
        if part.endswith("_aerial"):
            return part[: -len("_aerial")]
        if "_ground_" in part:
            return part.split("_ground_")[0]
    return None


def city_ids(*groups: list[SubmapRecord]) -> list[np.ndarray]:
    """City group ids for several record lists, consistent across them. When the sequence names do not
    name cities consistently (e.g. the real CS-Campus3D), everything is one group (id 0)."""
    names = [[_city_name(r) for r in g] for g in groups]
    flat = [n for g in names for n in g]
    if any(n is None for n in flat):
        return [np.zeros(len(g), np.int64) for g in groups]
    uniq = sorted(set(flat))
    idx = {n: i for i, n in enumerate(uniq)}
    return [np.array([idx[n] for n in g], np.int64) for g in names]


def load_records(records: list[SubmapRecord], cities: np.ndarray | None = None) -> CloudSet:
    """Read every record's ``.bin`` into one float32 array."""
    pts = np.empty((len(records), 4096, 3), np.float32)
    for i, r in enumerate(records):
        pts[i] = Campus3D.load(r)
    xy = np.array([[r.easting, r.northing] for r in records], np.float64).reshape(-1, 2)
    city = np.zeros(len(records), np.int64) if cities is None else np.asarray(cities, np.int64)
    return CloudSet(pts, xy, city)


def pair_masks(
    q_xy: np.ndarray, q_city: np.ndarray, d_xy: np.ndarray, d_city: np.ndarray,
    positive_radius: float = POSITIVE_RADIUS_M, negative_radius: float = 2 * POSITIVE_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, M)`` bool positives (same city, centre distance < positive_radius) and negatives (other
    city or distance >= negative_radius)."""
    dist = np.linalg.norm(q_xy[:, None, :] - d_xy[None, :, :], axis=2)
    same = q_city[:, None] == d_city[None, :]
    return same & (dist < positive_radius), ~same | (dist >= negative_radius)


def aerial_positives(ground: CloudSet, aerial: CloudSet, radius: float = POSITIVE_RADIUS_M) -> list[np.ndarray]:
    """Per ground submap, the aerial rows of the same city closer than ``radius`` (sorted int64)."""
    from scipy.spatial import cKDTree

    out: list[np.ndarray] = []
    tree = cKDTree(aerial.xy)
    for i, cand in enumerate(tree.query_ball_point(ground.xy, r=radius)):
        c = np.asarray(sorted(cand), np.int64)
        if len(c):
            c = c[(aerial.city[c] == ground.city[i]) & (np.linalg.norm(aerial.xy[c] - ground.xy[i], axis=1) < radius)]
        out.append(c)
    return out


def info_nce(fq: torch.Tensor, fd: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor,
             temperature: float = 0.1) -> torch.Tensor:
    """Symmetric InfoNCE of paired descriptors: query ``i``'s positive is database row ``i``.

    ``fq (B, D), fd (M, D)`` L2-normalised, ``M >= B``: rows ``B..M`` are extra negatives (hard
    negatives), used in the query->database direction only; ``positives / negatives (B, M)`` bool
    masks: other positives and the ambiguous band (neither) are left out of the softmax denominators.
    """
    b, m = fq.shape[0], fd.shape[0]
    eye = torch.zeros(b, m, dtype=torch.bool, device=fq.device)
    eye[:, :b] = torch.eye(b, dtype=torch.bool, device=fq.device)
    keep = eye | (negatives & ~positives)
    logits = (fq @ fd.T / temperature).masked_fill(~keep, float("-inf"))
    target = torch.arange(b, device=fq.device)
    return 0.5 * (torch.nn.functional.cross_entropy(logits, target)
                  + torch.nn.functional.cross_entropy(logits[:, :b].T, target))


@dataclass(frozen=True)
class GlobalLoss:
    """The scene-level metric loss: ``kind`` ``"triplet"`` (the paper's batch-hard triplet, margin from
    the network config) or ``"ms"`` (:func:`model.network.losses.multi_similarity` with ``ms_alpha``,
    ``ms_beta``, ``ms_base`` (cosine similarity) and ``ms_eps`` (mining margin))."""

    kind: str = "triplet"
    ms_alpha: float = 2.0
    ms_beta: float = 50.0
    ms_base: float = 0.5
    ms_eps: float = 0.1

    def __post_init__(self) -> None:
        if self.kind not in ("triplet", "ms"):
            raise ValueError(f"global loss must be 'triplet' or 'ms', got {self.kind!r}")

    def __call__(self, fq: torch.Tensor, fd: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor,
                 margin: float) -> tuple[torch.Tensor, dict[str, float]]:
        """``(Q, D), (M, D), (Q, M), (Q, M)`` -> ``(loss, stats)``."""
        if self.kind == "ms":
            return multi_similarity(fq, fd, pos, neg, alpha=self.ms_alpha, beta=self.ms_beta, base=self.ms_base,
                                    mining_eps=self.ms_eps)
        return batch_hard_triplet(fq, fd, pos, neg, margin=margin)


def objective_step(objective: Any, model: RetrievalModel, q: torch.Tensor, d: torch.Tensor, pos: torch.Tensor,
                   neg: torch.Tensor, *, margin: float, ssl_weight: float, nce_weight: float,
                   nce_temperature: float, global_loss: GlobalLoss | None = None,
                   bf16: bool = False) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
    """``L = L_global + nce_weight * L_NCE + ssl_weight * L_SSL`` on one batch (SSL when ``objective``).

    ``q (B, N, 3)``, ``d (M, N, 3)`` with ``M >= B`` (rows ``B..M`` extra negatives); ``L_global`` is
    ``global_loss`` (default the batch-hard triplet; logged as ``loss/triplet`` either way). ``bf16``:
    the forward passes under CPU/CUDA bfloat16 autocast, the losses in float32. With ``nce_weight = 0``
    and the triplet this is exactly :class:`TrainingObjective`. Returns ``(loss, descriptors (B + M, D)
    detached float32, stats)``.
    """
    bq = q.shape[0]
    gl = global_loss or GlobalLoss()
    with torch.autocast(q.device.type, dtype=torch.bfloat16, enabled=bool(bf16)):
        if objective is not None:
            out = model(torch.cat([q, d]), return_patches=True)
            with torch.no_grad():
                t_out = objective.teacher.parts[0].forward_batch(out.batch)
            l_ssl, stats = objective.ssl(out.batch, out.patches, t_out.patches, objective.heads,
                                         objective.teacher.parts[1])
            desc = out.descriptor
        else:
            desc = model(torch.cat([q, d]))
            l_ssl, stats = None, {}
    desc = desc.float()
    l_ssl = l_ssl.float() if l_ssl is not None else None
    l_trip, s2 = gl(desc[:bq], desc[bq:], pos, neg, margin)
    stats = {**stats, **s2}
    loss = l_trip
    if nce_weight > 0:
        l_nce = info_nce(desc[:bq], desc[bq:], pos, neg, nce_temperature)
        loss = loss + nce_weight * l_nce
        stats["loss/nce"] = float(l_nce.detach())
    stats["loss/global"] = float(loss.detach())
    stats["loss/triplet"] = float(l_trip.detach())
    if l_ssl is not None:
        loss = loss + ssl_weight * l_ssl
    stats["loss/total"] = float(loss.detach())
    return loss, desc.detach(), stats


# ------------------------------------------------------------------------------ hard negatives


def distant_mask(aerial: CloudSet, q_xy: np.ndarray, q_city: np.ndarray, negative_radius: float) -> np.ndarray:
    """``(K,)`` bool: aerial submaps that are negatives of every query (other city or ``>=
    negative_radius`` metres from each of the ``(Q, 2)`` query centres of the same city)."""
    ok = np.ones(len(aerial.xy), bool)
    for xy, c in zip(q_xy, q_city, strict=True):
        ok &= (aerial.city != c) | (np.linalg.norm(aerial.xy - xy, axis=1) >= negative_radius)
    return ok


def pick_hard_negatives(bank: np.ndarray, seen: np.ndarray, anchors: np.ndarray, allowed: np.ndarray, n: int,
                        rng: np.random.Generator, pool: int = 8) -> np.ndarray:
    """``n`` distinct aerial rows to add to a batch as hard negatives.

    ``bank (K, D)`` last descriptors of the aerial submaps (valid where ``seen``), ``anchors (A,)`` the
    batch's aerial positives, ``allowed (K,)`` the geographically distant rows (:func:`distant_mask`).
    Anchor ``j`` in turn (cyclically) takes one row at random among the ``pool`` allowed, seen rows whose
    bank descriptor is most similar to the anchor's (random allowed rows while the bank is empty).
    """
    cand = np.nonzero(allowed)[0]
    if n <= 0 or not len(cand):
        return np.zeros(0, np.int64)
    chosen: list[int] = []
    known = cand[seen[cand]]
    sims = bank[known] @ bank[anchors].T if len(known) else np.zeros((0, len(anchors)), np.float32)
    for j in range(n):
        a = j % len(anchors)
        if len(known) and seen[anchors[a]]:
            order = np.argsort(-sims[:, a], kind="stable")
            top = [int(known[i]) for i in order[: pool + len(chosen)] if int(known[i]) not in chosen][:pool]
            if top:
                chosen.append(top[int(rng.integers(len(top)))])
                continue
        rest = np.setdiff1d(cand, np.asarray(chosen, np.int64))
        if not len(rest):
            break
        chosen.append(int(rng.choice(rest)))
    return np.asarray(chosen, np.int64)


# ---------------------------------------------------------------------------------- augmentation


def augment(points: np.ndarray, rng: np.random.Generator, *, rotate: bool = True, jitter_sigma: float = 0.005,
            jitter_clip: float = 0.02, dropout_max: float = 0.2, occlusion: float = 0.0,
            field_of_view: float = 0.0, yaw_span_deg: float = 360.0) -> np.ndarray:
    """Training augmentation of one ``(N, 3)`` float32 submap in ``[-1, 1]`` (see the module docstring)."""
    p = points
    if occlusion > 0 and rng.random() < occlusion:
        p = occlude_wedge(p, rng)
    if field_of_view > 0 and rng.random() < field_of_view:
        p = restrict_field_of_view(p, rng)
    if rotate:
        half = math.radians(yaw_span_deg) / 2.0
        yaw = rng.uniform(0.0, 2.0 * math.pi) if yaw_span_deg >= 360.0 else rng.uniform(-half, half)
        p = rotate_z(p, float(yaw), rng)
    if jitter_sigma > 0:
        noise = np.clip(rng.normal(0.0, jitter_sigma, p.shape), -jitter_clip, jitter_clip)
        p = p + noise.astype(np.float32)
    if dropout_max > 0:
        n = len(p)
        n_drop = int(rng.uniform(0.0, dropout_max) * n)
        if n_drop:
            drop = rng.choice(n, size=n_drop, replace=False)
            keep = np.setdiff1d(np.arange(n), drop, assume_unique=True)
            p = p.copy()
            p[drop] = p[rng.choice(keep, size=n_drop)]
    return np.clip(p, -1.0, 1.0).astype(np.float32)


def occlude_wedge(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(N, 3)`` points without those of a random azimuth wedge of 90 to 300 degrees about the centre (what a
    blind side or a forward-looking solid-state scanner's 60 to 270 degrees leave), replaced by copies of the
    others (N unchanged; the points as they are when fewer than 5 % would stay)."""
    start = rng.uniform(0.0, 2.0 * math.pi)
    width = rng.uniform(0.5 * math.pi, 5.0 * math.pi / 3.0)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    return refill_lost(points, np.mod(azimuth - start, 2.0 * math.pi) < width, rng)


def refill_lost(points: np.ndarray, lost: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(N, 3)`` points with those where ``lost (N,) bool`` replaced by random copies of the others (N unchanged);
    the points as they are when fewer than 5 % would stay."""
    keep = np.nonzero(~lost)[0]
    if len(keep) < 0.05 * len(points):
        return points
    out = points.copy()
    out[lost] = points[rng.choice(keep, size=int(lost.sum()))]
    return out


def restrict_field_of_view(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(N, 3)`` points, in ``[-1, 1]``, that a forward-looking scanner sees while walking: those inside a cone
    of random full width 40 to 240 degrees facing a random azimuth, its apex 0 to 0.8 (0 to 40 m) behind the
    centre along that azimuth. The others are replaced by copies of the kept ones (N unchanged; the points as
    they are when fewer than 5 % would stay)."""
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    half_width = math.radians(rng.uniform(20.0, 120.0))
    behind = rng.uniform(0.0, 0.8)
    forward = np.array([math.cos(azimuth), math.sin(azimuth)], np.float32)
    rel = points[:, :2] + behind * forward
    along = rel @ forward
    return refill_lost(points, along <= np.linalg.norm(rel, axis=1) * math.cos(half_width), rng)


def rotate_batch(points: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotate each ``(B, N, 3)`` cloud by a seeded random yaw (evaluation's "unknown heading").

    Returns ``(rotated (B, N, 3) float32, yaws (B,) radians)``.
    """
    rng = np.random.default_rng([seed, 7919])
    yaws = rng.uniform(0.0, 2.0 * math.pi, len(points))
    out = np.stack([rotate_z(p, float(y), rng) for p, y in zip(points, yaws, strict=True)]) if len(points) else points
    return out.astype(np.float32), yaws


# ------------------------------------------------------------------------------------ schedule


def lr_at(step: int, total_steps: int, lr: float, warmup_frac: float = 0.03) -> float:
    """Learning rate at global ``step`` (0-based): linear warm-up then cosine decay to 0."""
    warm = max(1, int(round(warmup_frac * total_steps)))
    if step < warm:
        return lr * (step + 1) / warm
    t = (step - warm) / max(1, total_steps - warm)
    return lr * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))


def ssl_warmup_epochs(epochs: int) -> int:
    """Teacher warm-up epochs scaled to the run: the paper's 20 of 300 (1/15), at least 1."""
    return max(1, int(round(epochs / 15)))


def resolve_device(device: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


# -------------------------------------------------------------------------------- validation


@dataclass
class QuickVal:
    """A fixed validation subset: rotated queries, a subset database and the positives."""

    queries: np.ndarray
    database: np.ndarray
    positives: list[np.ndarray]
    eval_set: int


def make_quick_val(ds: Campus3D, eval_set: int, n_queries: int, n_database: int, seed: int) -> QuickVal | None:
    """Pick ``n_queries`` queries (evenly spaced) of ``eval_set`` with a positive, their positives plus
    random other aerial submaps up to ``n_database``; the queries are rotated by seeded yaws."""
    if eval_set >= len(ds.eval_sets) or n_queries <= 0:
        return None
    es = ds.eval_sets[eval_set]
    db_xy = np.array([[r.easting, r.northing] for r in es.database], np.float64).reshape(-1, 2)
    q_xy = np.array([[r.easting, r.northing] for r in es.queries], np.float64).reshape(-1, 2)
    from model.metrics import positives_within

    if not len(db_xy) or not len(q_xy):
        return None
    pos = positives_within(q_xy, db_xy)
    have = np.array([i for i, p in enumerate(pos) if len(p)], np.int64)
    if not len(have):
        return None
    qi = have[np.linspace(0, len(have) - 1, min(n_queries, len(have))).round().astype(np.int64)]
    qi = np.unique(qi)
    rng = np.random.default_rng([seed, 31337])
    need = np.unique(np.concatenate([pos[i] for i in qi]))
    rest = np.setdiff1d(np.arange(len(db_xy)), need)
    extra = rng.choice(rest, size=max(0, min(len(rest), n_database - len(need))), replace=False)
    di = np.sort(np.concatenate([need, extra]).astype(np.int64))
    queries = np.stack([Campus3D.load(es.queries[i]) for i in qi])
    queries, _ = rotate_batch(queries, seed)
    database = np.stack([Campus3D.load(es.database[i]) for i in di])
    vpos = positives_within(q_xy[qi], db_xy[di])
    return QuickVal(queries, database, vpos, eval_set)


@torch.no_grad()
def embed_points(model: RetrievalModel, points: np.ndarray, device: torch.device, batch: int = 32) -> np.ndarray:
    """``(K, N, 3)`` -> ``(K, D)`` float32 descriptors (the model in eval mode for the call)."""
    was = model.training
    model.eval()
    out = []
    for i in range(0, len(points), batch):
        out.append(model(torch.from_numpy(np.ascontiguousarray(points[i : i + batch])).to(device)).float().cpu().numpy())
    model.train(was)
    return np.concatenate(out) if out else np.zeros((0, model.config.descriptor_dim), np.float32)


def quick_validate(model: RetrievalModel, qv: QuickVal, device: torch.device) -> dict[str, float]:
    """AR@1 / AR@5 (fractions) on the quick-validation subset."""
    from model.metrics import recall_at_n

    fq = embed_points(model, qv.queries, device)
    fd = embed_points(model, qv.database, device)
    n_max = min(20, len(qv.database))
    rec, _ = recall_at_n(1.0 - fq @ fd.T, qv.positives, n_max=n_max)
    return {"val/ar1": float(rec[0]), "val/ar5": float(rec[min(4, n_max - 1)]), "val/ar20": float(rec[n_max - 1]),
            "val/erank_db": round(effective_rank(torch.from_numpy(fd)), 3),
            "val/erank_q": round(effective_rank(torch.from_numpy(fq)), 3),
            "val/queries": len(qv.queries), "val/database": len(qv.database)}


# ---------------------------------------------------------------------------------------- train


def _atomic_torch_save(obj: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def within_city_sets(root: str | Path, n_sets: int) -> list[int]:
    """Indices of the within-city evaluation sets (by ``build.json`` names; else ``[0]``)."""
    info = read_build(root)
    sets = [s["index"] for s in info.get("evaluation_sets", []) if "within-city" in s.get("name", "")]
    return sets or ([0] if n_sets else [])


def train(data_root: str | Path, out_dir: str | Path, config: TrainConfig, *, resume: bool = False,
          stop_after_epochs: int | None = None, device: str = "auto", num_threads: int | None = None,
          progress: bool = True) -> dict[str, Any]:
    """Train a retrieval network as ``config`` says; returns a summary dict (history, paths, hyper-parameters).

    Run controls (not part of the run's identity, free to change on resume): ``resume`` continues from
    ``out_dir/checkpoint.pt`` (one of the same ``config``; else ``ValueError``); ``stop_after_epochs`` stops
    (with a checkpoint) after that many epochs of this call, for tests of resume and for splitting a run over
    sessions (the schedule still spans ``config.epochs``); ``device`` ``auto`` (CUDA when available), ``cpu``,
    ``cuda:1``, ...; ``num_threads`` torch (and FAISS) CPU threads for the call (:func:`model.runtime.threads`,
    restored on return; None: unchanged); ``progress`` a progress bar and the epoch lines on stdout.

    On ``config.nce_weight``: the paper's loss alone (0) collapsed on our data (every descriptor to one point,
    loss = margin, within ~40 steps at lr 5e-4 and ~100 at 1e-4; see :func:`objective_step`). On
    ``config.hard_negatives``: :func:`pick_hard_negatives` (the descriptor bank is part of the checkpoint).
    bf16 autocast is not offered: the octree ops' hand-written backward (``model/network/ops.py``) mixes
    dtypes under it, and its forward gain was 8 % CPU time (``bench/bench_model.py --train-variants``).
    """
    if not isinstance(config, TrainConfig):
        raise TypeError(f"config must be a TrainConfig, got {type(config).__name__}")
    if stop_after_epochs is not None and (isinstance(stop_after_epochs, bool) or int(stop_after_epochs) < 1):
        raise ValueError(f"stop_after_epochs must be a positive integer or None, got {stop_after_epochs!r}")
    t_start = time.time()
    with threads(num_threads):
        spec = _run_spec(data_root, out_dir, config, device=device, progress=progress)
        data = _load_train_data(data_root, config)
        hparams = _hparams(spec, data)
        trainee = _build_trainee(spec)
        state = _start_state(spec, hparams, trainee, len(data.aerial.xy), resume)
        write_train_config(config, spec.out)
        run_wall = _train_epochs(spec, data, hparams, trainee, state, stop_after_epochs)
        return _finish(spec, data, hparams, trainee, state, t_start, run_wall)


# ------------------------------------------------------------------------------ train: the parts

# the per-step log fields whose epoch means go to ``epochs.jsonl`` (``mean/<field>``)
_EPOCH_MEAN_FIELDS = ("loss/total", "loss/global", "loss/triplet", "loss/nce", "ssl/loss", "ssl/teacher_entropy",
                      "triplet/active", "triplet/pos_dist", "triplet/neg_dist", "ms/pos_sim", "ms/neg_sim")


@dataclass(frozen=True)
class _RunSpec:
    """The resolved arguments of one :func:`train` call: its :class:`TrainConfig` ``config``, the network
    config with the run's schedule ``cfg``, device, global loss, augmentation keywords; ``out`` the run
    directory (created)."""

    data_root: str | Path
    out: Path
    config: TrainConfig
    cfg: NetworkConfig
    dev: torch.device
    gl: GlobalLoss
    aug_kw: dict[str, Any]
    progress: bool

    @property
    def epochs(self) -> int:
        return self.config.epochs

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def ssl(self) -> bool:
        return self.config.ssl


@dataclass
class _TrainData:
    """The preloaded training data: ground queries and aerial submaps, per-ground aerial positives,
    ``usable (U,)`` ground rows with a positive, batch size ``bq`` (queries per step), the schedule's step
    counts, the radii (m, from ``build.json``) and the quick-validation subset."""

    build: dict[str, Any]
    ground: CloudSet
    aerial: CloudSet
    positives: list[np.ndarray]
    usable: np.ndarray
    pos_r: float
    neg_r: float
    bq: int
    steps_per_epoch: int
    total_steps: int
    qv: QuickVal | None


@dataclass
class _Trainee:
    """The trained modules: the student ``model``, the SSL ``objective`` (heads and teacher; None without
    SSL), the optimised ``params`` and the optimiser."""

    model: RetrievalModel
    objective: TrainingObjective | None
    params: list[torch.nn.Parameter]
    opt: torch.optim.Optimizer

    @property
    def trained(self) -> torch.nn.Module:
        """The module whose state the checkpoint holds (the objective with SSL, else the model)."""
        return self.objective if self.objective is not None else self.model


@dataclass
class _TrainState:
    """The run's progress, saved in the checkpoint: first epoch of this call, global step, per-epoch
    history, best quick validation, wall seconds of earlier calls, the descriptor bank ``(K, D)`` float32
    and its ``seen (K,)`` bool mask (one row per aerial submap)."""

    start_epoch: int
    global_step: int
    history: list[dict[str, Any]]
    best: dict[str, Any]
    wall_prev: float
    bank: np.ndarray
    seen: np.ndarray


def _run_spec(data_root: str | Path, out_dir: str | Path, config: TrainConfig, *, device: str,
              progress: bool) -> _RunSpec:
    """Resolve :func:`train`'s arguments; creates ``out_dir``."""
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return _RunSpec(data_root, out, config, config.network_config(), dev, config.global_loss_fn(),
                    config.augmentation.model_dump(), bool(progress))


def _load_train_data(data_root: str | Path, config: TrainConfig) -> _TrainData:
    """Read the training submaps, their positives, the step counts and the quick-validation subset."""
    ds = Campus3D(data_root)
    build = read_build(data_root)
    neg_r = config.negative_radius_m or float(build.get("params", {}).get("negative_radius", 2 * POSITIVE_RADIUS_M))
    pos_r = config.positive_radius_m or float(build.get("params", {}).get("positive_radius", POSITIVE_RADIUS_M))
    if neg_r < pos_r:
        raise ValueError(f"negative radius {neg_r:g} m is less than the positive radius {pos_r:g} m")
    gc, ac = city_ids(ds.train_queries, ds.train_database)
    ground = load_records(ds.train_queries, gc)
    aerial = load_records(ds.train_database, ac)
    positives = aerial_positives(ground, aerial, pos_r)
    usable = np.array([i for i, p in enumerate(positives) if len(p)], np.int64)
    if len(usable) < 2:
        raise ValueError(f"{data_root}: fewer than 2 ground submaps with an aerial positive")
    bq = min(config.batch_queries, len(usable))
    steps_per_epoch = len(usable) // bq
    if config.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, config.max_steps_per_epoch)
    total_steps = steps_per_epoch * config.epochs
    val_sets = within_city_sets(data_root, len(ds.eval_sets))
    qv = (make_quick_val(ds, val_sets[0], config.val_queries, config.val_database, config.seed)
          if val_sets else None)
    return _TrainData(build, ground, aerial, positives, usable, pos_r, neg_r, bq, steps_per_epoch, total_steps, qv)


def _hparams(spec: _RunSpec, data: _TrainData) -> dict[str, Any]:
    """The run's hyper-parameters (summary, model cards; their scalars go into the checkpoint). The keys are
    read back (resume checks, ``runs/card_extra.py``): keep them."""
    cfg, gl, qv, tc = spec.cfg, spec.gl, data.qv, spec.config
    return {
        "epochs": tc.epochs, "steps_per_epoch": data.steps_per_epoch, "total_steps": data.total_steps,
        "batch_queries": data.bq, "clouds_per_step": 2 * data.bq, "lr": tc.lr, "weight_decay": tc.weight_decay,
        "optimizer": "AdamW(betas=(0.9, 0.999))", "schedule": "linear warm-up 3% of steps, cosine to 0 (per step)",
        "grad_clip": tc.grad_clip, "triplet_margin": cfg.triplet_margin, "mining": "batch-hard (in-batch aerial "
        f"submaps as the database; positives < {data.pos_r:g} m same city, negatives >= {data.neg_r:g} m or other city)",
        "global_loss": ("batch-hard triplet" if gl.kind == "triplet" else
                        f"multi-similarity (alpha {gl.ms_alpha:g}, beta {gl.ms_beta:g}, base {gl.ms_base:g}, "
                        f"eps {gl.ms_eps:g})")
        + (f" + {tc.nce_weight:g} x symmetric InfoNCE (tau {tc.nce_temperature:g}, in-batch pairs)"
           if tc.nce_weight > 0 else ""),
        "loss_kind": gl.kind, "ms": dataclasses.asdict(gl), "hard_negatives": tc.hard_negatives,
        "init": _init_label(tc.init),
        "nce_weight": tc.nce_weight, "nce_temperature": tc.nce_temperature,
        "ssl": tc.ssl, "ssl_weight": cfg.ssl_weight if tc.ssl else 0.0, "ssl_warmup_epochs": cfg.warmup_epochs,
        "ema_momentum": cfg.ema_momentum, "teacher_temp": cfg.teacher_temp, "student_temp": cfg.student_temp,
        "augmentation": {**AUGMENTATION, **spec.aug_kw}, "seed": tc.seed, "device": str(spec.dev),
        "num_threads": torch.get_num_threads(), "positive_radius": data.pos_r, "negative_radius": data.neg_r,
        "quick_val": {"eval_set": qv.eval_set if qv else None, "queries": len(qv.queries) if qv else 0,
                      "database": len(qv.database) if qv else 0, "rotated": True},
    }


def _build_trainee(spec: _RunSpec) -> _Trainee:
    """The model from ``torch.manual_seed(seed)`` (or the config's ``init`` weights), the SSL objective, AdamW."""
    torch.manual_seed(spec.seed)
    model = build_network(spec.cfg)
    if spec.config.init is not None:
        _load_init(model, spec.cfg, spec.config.init)
    objective = None
    if spec.ssl:
        from model.network.objective import TrainingObjective

        objective = TrainingObjective(model, spec.cfg)
        objective.to(spec.dev)
        params = list(objective.parameters())
    else:
        model.to(spec.dev)
        params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=spec.config.lr, betas=(0.9, 0.999), weight_decay=spec.config.weight_decay)
    return _Trainee(model, objective, params, opt)


def _start_state(spec: _RunSpec, hparams: dict[str, Any], trainee: _Trainee, n_aerial: int,
                 resume: bool) -> _TrainState:
    """A fresh state (and, without ``resume``, no old logs), or the checkpoint's when resuming from one
    (loaded into ``trainee``; a checkpoint of a different run raises ``ValueError``)."""
    state = _TrainState(0, 0, [], {"val/ar1": -1.0, "epoch": -1}, 0.0,
                        np.zeros((n_aerial, spec.cfg.descriptor_dim), np.float32), np.zeros(n_aerial, bool))
    ck_path = spec.out / CHECKPOINT
    if resume and ck_path.is_file():
        ck = torch.load(ck_path, map_location=spec.dev, weights_only=True)
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ck_path}: not an agloc training checkpoint")
        _check_same_run(ck, ck_path, spec, hparams)
        trainee.trained.load_state_dict(ck["state"])
        trainee.opt.load_state_dict(ck["optimizer"])
        state.start_epoch, state.global_step = int(ck["epoch"]), int(ck["global_step"])
        state.history = json.loads(ck["history"])
        state.best = json.loads(ck["best"])
        state.wall_prev = float(ck["wall_s"])
        if "bank" in ck:
            state.bank, state.seen = ck["bank"].numpy().copy(), ck["bank_seen"].numpy().copy()
    elif not resume:
        for name in ("log.jsonl", "epochs.jsonl"):
            (spec.out / name).unlink(missing_ok=True)
    return state


def _check_same_run(ck: dict[str, Any], ck_path: Path, spec: _RunSpec, hparams: dict[str, Any]) -> None:
    """``ValueError`` unless checkpoint ``ck`` is of this run: the same :class:`TrainConfig` (checkpoints
    written since it exists hold it) and the same schedule-defining hyper-parameters (every checkpoint;
    ``hparams["init"]`` includes the initial weights' hash)."""
    old = {"loss_kind": "triplet", "hard_negatives": 0, "init": "random"}  # before these options existed
    same = {k: ck["hparams"].get(k, old.get(k)) for k in ("epochs", "steps_per_epoch", "batch_queries", "seed",
                                                          "ssl", "lr", "nce_weight", *old)}
    mine = {k: hparams[k] for k in same}
    if same != mine or ck["config_name"] != spec.cfg.name:
        raise ValueError(f"{ck_path}: checkpoint of a different run ({same}, {ck['config_name']}); "
                         f"this run: {mine}, {spec.cfg.name}")
    if "train_config" in ck:
        # through the model, so that fields added since the checkpoint compare at their defaults
        theirs = TrainConfig.model_validate_json(ck["train_config"]).model_dump(mode="json")
        ours = spec.config.model_dump(mode="json")
        diff = [f"{k} {theirs.get(k)!r} (checkpoint) vs {ours.get(k)!r}" for k in sorted(set(theirs) | set(ours))
                if theirs.get(k) != ours.get(k)]
        if diff:
            raise ValueError(f"{ck_path}: checkpoint of a different run: {'; '.join(diff)}")


def _train_epochs(spec: _RunSpec, data: _TrainData, hparams: dict[str, Any], trainee: _Trainee,
                  state: _TrainState, stop_after_epochs: int | None) -> float:
    """Run the epochs from ``state.start_epoch`` (at most ``stop_after_epochs`` of them), appending to
    ``log.jsonl`` / ``epochs.jsonl``; returns the ``time.time()`` (s) at which the epoch loop started."""
    log = (spec.out / "log.jsonl").open("a")
    elog = (spec.out / "epochs.jsonl").open("a")
    run_wall = time.time()
    end_epoch = spec.epochs if stop_after_epochs is None else min(spec.epochs,
                                                                  state.start_epoch + int(stop_after_epochs))
    try:
        for epoch in range(state.start_epoch, end_epoch):
            t_epoch = time.time()
            sums = _run_epoch(spec, data, trainee, state, epoch, log)
            _end_epoch(spec, data, hparams, trainee, state, epoch, sums, t_epoch, run_wall, elog)
    finally:
        log.close()
        elog.close()
    return run_wall


def _run_epoch(spec: _RunSpec, data: _TrainData, trainee: _Trainee, state: _TrainState, epoch: int,
               log: TextIO) -> dict[str, float]:
    """The steps of epoch ``epoch`` (0-based; its RNGs seeded from ``(seed, epoch)``), one ``log`` line
    each; returns the sums over the steps of the :data:`_EPOCH_MEAN_FIELDS` present."""
    from tqdm import tqdm

    rng = np.random.default_rng([spec.seed, epoch])
    torch.manual_seed(spec.seed * 100003 + epoch)
    trainee.trained.train()
    perm = rng.permutation(data.usable)
    sums: dict[str, float] = {}
    bar = tqdm(range(data.steps_per_epoch), desc=f"epoch {epoch + 1}/{spec.epochs}", disable=not spec.progress,
               dynamic_ncols=True, leave=True)
    for s in bar:
        rec = _train_step(spec, data, trainee, state, epoch, s, perm[s * data.bq : (s + 1) * data.bq], rng)
        log.write(json.dumps(rec) + "\n")
        for k in _EPOCH_MEAN_FIELDS:
            if k in rec:
                sums[k] = sums.get(k, 0.0) + float(rec[k])
        bar.set_postfix(_step_postfix(rec))
    bar.close()
    log.flush()
    return sums


def _sample_batch(spec: _RunSpec, data: _TrainData, state: _TrainState, qi: np.ndarray,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step's batch for the ground rows ``qi (B,)``: returns the aerial rows ``pi (B + H,)`` int64 (a
    random positive per query, then ``H`` hard negatives), the augmented clouds ``(B, N, 3)`` and
    ``(B + H, N, 3)`` float32 and the ``(B, B + H)`` bool positive and negative masks."""
    pi = np.array([rng.choice(data.positives[i]) for i in qi], np.int64)
    if spec.config.hard_negatives:
        allowed = distant_mask(data.aerial, data.ground.xy[qi], data.ground.city[qi], data.neg_r)
        pi = np.concatenate([pi, pick_hard_negatives(state.bank, state.seen, pi, allowed, spec.config.hard_negatives, rng)])
    qpts = np.stack([augment(data.ground.points[i], rng, **spec.aug_kw) for i in qi])
    dpts = np.stack([augment(data.aerial.points[i], rng, **{**spec.aug_kw, "occlusion": 0.0, "field_of_view": 0.0})
                     for i in pi])
    pmask, nmask = pair_masks(data.ground.xy[qi], data.ground.city[qi], data.aerial.xy[pi], data.aerial.city[pi],
                              data.pos_r, data.neg_r)
    return pi, qpts, dpts, pmask, nmask


def _train_step(spec: _RunSpec, data: _TrainData, trainee: _Trainee, state: _TrainState, epoch: int, s: int,
                qi: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    """Step ``s`` of ``epoch`` on the ground rows ``qi (B,)``: sample, forward, backward, optimiser and
    teacher updates, descriptor bank update; returns the step's ``log.jsonl`` record."""
    t0 = time.time()
    cfg, opt, objective = spec.cfg, trainee.opt, trainee.objective
    pi, qpts, dpts, pmask, nmask = _sample_batch(spec, data, state, qi, rng)
    lr_now = lr_at(state.global_step, data.total_steps, spec.config.lr)
    for g in opt.param_groups:
        g["lr"] = lr_now
    q_t, d_t, p_t, n_t = (torch.from_numpy(a).to(spec.dev) for a in (qpts, dpts, pmask, nmask))
    loss, desc, stats = objective_step(objective, trainee.model, q_t, d_t, p_t, n_t, margin=cfg.triplet_margin,
                                       ssl_weight=cfg.ssl_weight, nce_weight=spec.config.nce_weight,
                                       nce_temperature=spec.config.nce_temperature, global_loss=spec.gl)
    state.bank[pi] = desc[len(qi):].cpu().numpy()
    state.seen[pi] = True
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = float(torch.nn.utils.clip_grad_norm_(trainee.params, spec.config.grad_clip)) if spec.config.grad_clip else float("nan")
    opt.step()
    mom = objective.update_teacher(epoch) if objective is not None else None
    state.global_step += 1
    ent = [v for k, v in stats.items() if k.startswith("ssl/teacher_entropy@")]
    rec = {"epoch": epoch, "step": s, "global_step": state.global_step, "lr": lr_now, "grad_norm": gnorm,
           "teacher_momentum": mom, "seconds": round(time.time() - t0, 4),
           **{k: (round(v, 6) if isinstance(v, float) else v) for k, v in stats.items()}}
    if ent:
        rec["ssl/teacher_entropy"] = float(np.mean(ent))
    return rec


def _step_postfix(rec: dict[str, Any]) -> dict[str, str]:
    """The progress bar's fields of a step record (total, triplet, NCE and SSL losses, teacher entropy)."""
    post = {"loss": f"{rec['loss/total']:.4f}", "trip": f"{rec['loss/triplet']:.4f}"}
    if "loss/nce" in rec:
        post["nce"] = f"{rec['loss/nce']:.3f}"
    if "ssl/loss" in rec:
        post["ssl"] = f"{rec['ssl/loss']:.3f}"
        post["H_t"] = f"{rec.get('ssl/teacher_entropy', 0.0):.2f}"
    return post


def _end_epoch(spec: _RunSpec, data: _TrainData, hparams: dict[str, Any], trainee: _Trainee, state: _TrainState,
               epoch: int, sums: dict[str, float], t_epoch: float, run_wall: float, elog: TextIO) -> None:
    """After epoch ``epoch`` (0-based): quick validation, the ``epochs.jsonl`` line (printed with
    ``progress``), ``best.safetensors`` on a new best AR@1, the checkpoint. ``t_epoch`` / ``run_wall``:
    ``time.time()`` (s) at the epoch's / the epoch loop's start."""
    cfg = spec.cfg
    erec: dict[str, Any] = {"epoch": epoch + 1, "steps": data.steps_per_epoch, "global_step": state.global_step,
                            **{f"mean/{k}": v / max(1, data.steps_per_epoch) for k, v in sums.items()}}
    if data.qv is not None:
        erec.update(quick_validate(trainee.model, data.qv, spec.dev))
    erec["seconds"] = round(time.time() - t_epoch, 2)
    state.history.append(erec)
    elog.write(json.dumps(erec) + "\n")
    elog.flush()
    if spec.progress:
        print(json.dumps(erec), flush=True)
    is_best = data.qv is not None and erec["val/ar1"] > state.best["val/ar1"]
    if is_best:
        state.best = {"val/ar1": erec["val/ar1"], "epoch": epoch + 1}
    wall = state.wall_prev + time.time() - run_wall
    card = _card(spec, data.build, hparams, state.history, wall, epoch + 1, state.global_step)
    if is_best:
        from model.embed import save_model

        save_model(trainee.model, cfg, spec.out / "best.safetensors", {**card, "name": f"{cfg.name}-best",
                                                                        "selected": "best quick-validation AR@1"})
    _atomic_torch_save({
        "format": CHECKPOINT_FORMAT, "config_name": cfg.name, "config": cfg.to_json(),
        "train_config": spec.config.model_dump_json(),
        "hparams": {k: v for k, v in hparams.items() if isinstance(v, int | float | str | bool)},
        "state": trainee.trained.state_dict(), "optimizer": trainee.opt.state_dict(), "epoch": epoch + 1,
        "global_step": state.global_step, "history": json.dumps(state.history), "best": json.dumps(state.best),
        "wall_s": wall, "torch_rng": torch.get_rng_state(),
        "bank": torch.from_numpy(state.bank), "bank_seen": torch.from_numpy(state.seen),
    }, spec.out / CHECKPOINT)


def _finish(spec: _RunSpec, data: _TrainData, hparams: dict[str, Any], trainee: _Trainee, state: _TrainState,
            t_start: float, run_wall: float) -> dict[str, Any]:
    """Write ``summary.json`` (and ``final.safetensors`` once every epoch is done); returns the summary.
    ``t_start`` / ``run_wall``: ``time.time()`` (s) at the call's / the epoch loop's start."""
    cfg = spec.cfg
    wall = state.wall_prev + time.time() - run_wall
    done = len(state.history) >= spec.epochs
    summary: dict[str, Any] = {"out_dir": str(spec.out), "config": cfg.name, "epochs_done": len(state.history),
                               "epochs": spec.epochs, "global_step": state.global_step, "finished": done,
                               "history": state.history, "best": state.best, "hparams": hparams,
                               "train_config": spec.config.model_dump(mode="json"),
                               "wall_s": round(wall, 1), "setup_s": round(run_wall - t_start, 1)}
    if done:
        from model.embed import save_model

        card = _card(spec, data.build, hparams, state.history, wall, len(state.history), state.global_step)
        summary["model_hash"] = save_model(trainee.model, cfg, spec.out / "final.safetensors",
                                           {**card, "name": cfg.name, "selected": "final epoch"})
        summary["weights"] = str(spec.out / "final.safetensors")
    (spec.out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary


def _init_label(init: str | Path | None) -> str:
    """``"random"`` or ``"<name or path> sha256:<first 16 hex digits>"`` of the initial weights."""
    if init is None:
        return "random"
    from model.embed import resolve_weights
    from model.files import sha256_file

    return f"{init} sha256:{sha256_file(resolve_weights(init))[:16]}"


def _load_init(model: RetrievalModel, cfg: NetworkConfig, init: str | Path) -> None:
    """Copy the weights of ``init`` (same config name and shapes) into ``model``."""
    from model.embed import Embedder

    emb = Embedder.load(init, device="cpu")
    if emb.config.name != cfg.name:
        raise ValueError(f"--init {init}: config {emb.config.name!r}, this run trains {cfg.name!r}")
    model.load_state_dict(emb.model.state_dict(), strict=True)


def _card(spec: _RunSpec, build: dict, hparams: dict, history: list, wall: float, epochs_done: int,
          steps: int) -> dict[str, Any]:
    """Model-card fields of a training run (``save_model`` adds config, hash, parameters, design)."""
    cities = {k: {"seed": v.get("seed"), "role": v.get("role")} for k, v in build.get("cities", {}).items()}
    return {
        "training": {
            "data_root": str(spec.data_root), "cities": cities, "train_seed": spec.seed, "ssl": spec.ssl,
            "epochs": epochs_done, "steps": steps, "wall_time_s": round(wall, 1), "hyperparameters": hparams,
            "train_config": spec.config.model_dump(mode="json"), "history": history,
        },
        "metrics": {},
    }


# --------------------------------------------------------------------------------------- helpers


def load_checkpoint_model(path: str | Path) -> tuple[RetrievalModel, NetworkConfig, dict]:
    """The student :class:`RetrievalModel` of a training checkpoint (``torch.load(weights_only=True)``)."""
    ck = torch.load(path, map_location="cpu", weights_only=True)
    cfg = NetworkConfig.from_dict(json.loads(ck["config"]))
    model = build_network(cfg)
    state = ck["state"]
    if any(k.startswith("model.") for k in state):
        state = {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")}
    model.load_state_dict(state, strict=True)
    return model, cfg, ck
