"""One training objective object for the training loop: L_total = L_global + lambda * L_SSL.

Usage (per step)::

    obj = TrainingObjective(model, config)           # builds SSL heads, EMA teacher, SSL loss
    opt = torch.optim.AdamW(obj.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    loss, stats = obj(queries, database, positives)   # (Bq,N,3), (Bd,N,3), (Bq,Bd) bool
    opt.zero_grad(); loss.backward(); opt.step()
    obj.update_teacher(epoch)                         # EMA (m = 0 during warm-up)
"""

from __future__ import annotations

import torch
from torch import nn

from model.network.config import NetworkConfig
from model.network.losses import batch_hard_triplet, multi_similarity, total_loss
from model.network.model import RetrievalModel
from model.network.ssl import PatchSSLHeads, PatchSSLLoss, Teacher, teacher_momentum


class TrainingObjective(nn.Module):
    """Student (model + SSL heads), EMA teacher and both losses. ``parameters()`` = trainable ones.

    ``global_loss``: ``"triplet"`` (the paper's batch-hard triplet, ``config.triplet_margin``) or ``"ms"``
    (:func:`model.network.losses.multi_similarity` with its defaults), which does not collapse.
    """

    def __init__(self, model: RetrievalModel, config: NetworkConfig, symmetric_ssl: bool = True,
                 global_loss: str = "triplet") -> None:
        super().__init__()
        if global_loss not in ("triplet", "ms"):
            raise ValueError(f"global loss must be 'triplet' or 'ms', got {global_loss!r}")
        self.global_loss = global_loss
        self.config = config
        self.model = model
        self.heads = PatchSSLHeads(config, {d: model.backbone.channels(d) for d in config.feature_depths})
        self.ssl = PatchSSLLoss(config, symmetric=symmetric_ssl)
        self.teacher = Teacher(self.model, self.heads)

    def parameters(self, recurse: bool = True):  # noqa: ANN201 - iterator of the student's parameters
        """Trainable parameters: the student's (model + SSL heads); the teacher is EMA-only."""
        yield from self.model.parameters(recurse)
        yield from self.heads.parameters(recurse)

    def forward(
        self, queries: torch.Tensor, database: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Queries ``(Bq, N, 3)``, database clouds ``(Bd, N, 3)`` (same N), ``positives (Bq, Bd)`` bool.

        Returns ``(loss, stats)``; one octree batch holds all ``Bq + Bd`` clouds, SSL runs on every cloud.
        """
        bq = queries.shape[0]
        out = self.model(torch.cat([queries, database]), return_patches=True)
        with torch.no_grad():
            t_out = self.teacher.parts[0].forward_batch(out.batch)
        l_ssl, stats = self.ssl(out.batch, out.patches, t_out.patches, self.heads, self.teacher.parts[1])
        if self.global_loss == "ms":
            l_glob, s2 = multi_similarity(out.descriptor[:bq], out.descriptor[bq:], positives, negatives)
        else:
            l_glob, s2 = batch_hard_triplet(
                out.descriptor[:bq], out.descriptor[bq:], positives, negatives, margin=self.config.triplet_margin
            )
        stats.update(s2)
        loss = total_loss(l_glob, l_ssl, self.config.ssl_weight)
        stats["loss/global"] = float(l_glob.detach())
        stats["loss/total"] = float(loss.detach())
        return loss, stats

    @torch.no_grad()
    def update_teacher(self, epoch: int) -> float:
        """EMA step with the schedule's momentum for ``epoch``; returns the momentum used."""
        m = teacher_momentum(epoch, self.config)
        self.teacher.update(self.model, self.heads, momentum=m)
        return m
