"""CLI of the model side: ``agloc train``, ``agloc eval``, ``agloc model info``, ``agloc model ensemble``.

Each command is a ``configure_<name>(parser)`` (arguments only; imports nothing heavy) and
``run_<name>(args) -> int`` pair, wired by ``service/cli.py``; ``agloc`` is the only entry point
(``python -m model.commands``, the older spelling, only says so).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from pydantic import ValidationError

    from model.evaluate import EvalConfig
    from model.train import TrainConfig

ConfigT = TypeVar("ConfigT")


def _passive_omp() -> None:
    # Before torch is imported: the default active OpenMP wait makes 2-thread torch ~10x slower
    # when the cores are shared.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def option_name(field: object, options: Mapping[str, str]) -> str:
    """The command-line option that sets a config ``field``: ``options[field]``, else ``--<field with dashes>``."""
    return options.get(str(field), "--" + str(field).replace("_", "-"))


def option_errors(exc: ValidationError, options: Mapping[str, str]) -> str:
    """A config's validation errors as ``--option: message; ...`` (each field named by :func:`option_name`; an
    error of several fields together, without one, as its message alone), for the ``agloc <command>: error:
    ...`` line of every command built on a typed config."""
    return "; ".join(f"{option_name(e['loc'][0], options)}: {e['msg']}" if e["loc"] else e["msg"]
                     for e in exc.errors())


def config_or_none(command: str, build: Callable[[], ConfigT], options: Mapping[str, str]) -> ConfigT | None:
    """``build()``, the typed config of a command's options; None after printing ``agloc <command>: error:
    --option: message`` to stderr when the options do not validate (the command then exits 2)."""
    import sys

    from pydantic import ValidationError

    try:
        return build()
    except ValidationError as exc:
        print(f"agloc {command}: error: {option_errors(exc, options)}", file=sys.stderr)
        return None


# ------------------------------------------------------------------------------------------ train

NETWORK_PRESETS = ("paper", "small", "tiny", "polar", "polar_spectrum", "polar_rings8", "polar_oriented")
"""Names of ``model.network.config.CONFIGS`` (spelled out so that parsing the command line imports no torch)."""


def configure_train(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc train``."""
    parser.add_argument("data", help="CS-Campus3D-layout data set root (agloc dataset output or CS-Campus3D)")
    parser.add_argument("--out", required=True, help="run folder (checkpoint.pt, log.jsonl, final.safetensors + card)")
    parser.add_argument("--config", default="small", choices=NETWORK_PRESETS,
                        help="network preset (polar: the plan-view network, trained with --no-ssl)")
    parser.add_argument("--epochs", type=int, default=10, help="epochs of the schedule (default 10)")
    parser.add_argument("--steps-per-epoch", type=int, default=None,
                        help="cap on steps per epoch (default: one pass over the ground queries)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-ssl", action="store_true", help="triplet loss only (the SSL ablation)")
    parser.add_argument("--batch-queries", type=int, default=8, help="ground queries per step (+ one aerial each)")
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--nce-weight", type=float, default=1.0,
                        help="weight of the extra in-batch InfoNCE term (0 = the paper's triplet alone, which "
                        "collapsed on our data; default 1)")
    parser.add_argument("--nce-temperature", type=float, default=0.1)
    parser.add_argument("--loss", default="triplet", choices=["triplet", "ms"],
                        help="scene-level loss: the paper's batch-hard triplet or multi-similarity (default triplet)")
    parser.add_argument("--hard-negatives", type=int, default=0,
                        help="extra aerial submaps per step, geographically distant, mined from a descriptor bank")
    parser.add_argument("--positive-radius", type=float, default=None,
                        help="m: training positives are same-city aerial submaps closer than this (default: the "
                        "data set's, 100 m)")
    parser.add_argument("--negative-radius", type=float, default=None,
                        help="m: same-city aerial submaps at least this far are negatives (default: the data "
                        "set's, 200 m)")
    parser.add_argument("--occlusion", type=float, default=0.0,
                        help="probability that a ground submap loses a random 90-300 degree wedge (default 0)")
    parser.add_argument("--field-of-view", type=float, default=0.0,
                        help="probability that a ground submap keeps only a forward-looking scanner's view: a "
                        "random 40-240 degree cone, its apex 0-40 m behind the centre (default 0)")
    parser.add_argument("--yaw-span", type=float, default=360.0, metavar="DEG",
                        help="the random training yaw of every submap is uniform over this span centred on 0 "
                        "(default 360: any heading; e.g. 22.5 for polar_oriented, whose queries are turned "
                        "onto the sector grid by yaw_tta 16)")
    parser.add_argument("--init", default=None,
                        help="start from these weights (shipped name or .safetensors of the same config)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:1, ...")
    parser.add_argument("--threads", type=_positive_int, default=None,
                        help="torch (and FAISS) CPU threads for the run (default: unchanged)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--stop-after", type=_positive_int, default=None,
                        help="stop after this many epochs (resume later)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _positive_int(text: str) -> int:
    """argparse type of a run control that must be >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


# TrainConfig field -> the ``agloc train`` option that sets it (the others are ``--<field with dashes>``)
_TRAIN_OPTION = {"network": "--config", "max_steps_per_epoch": "--steps-per-epoch", "global_loss": "--loss",
                 "ssl": "--no-ssl", "positive_radius_m": "--positive-radius", "negative_radius_m": "--negative-radius",
                 "augmentation": "--occlusion", "yaw_span_deg": "--yaw-span"}


def train_config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`model.train.TrainConfig` of parsed ``agloc train`` options (pydantic's ``ValidationError``
    on invalid values; the fields without an option keep their defaults)."""
    from model.train import Augmentation, TrainConfig

    return TrainConfig(network=args.config, epochs=args.epochs, max_steps_per_epoch=args.steps_per_epoch,
                       seed=args.seed, ssl=not args.no_ssl, batch_queries=args.batch_queries, lr=args.lr,
                       nce_weight=args.nce_weight, nce_temperature=args.nce_temperature, global_loss=args.loss,
                       hard_negatives=args.hard_negatives, init=args.init, positive_radius_m=args.positive_radius,
                       negative_radius_m=args.negative_radius, augmentation=Augmentation(occlusion=args.occlusion,
                                                                             field_of_view=args.field_of_view,
                                                                             yaw_span_deg=args.yaw_span))


def run_train(args: argparse.Namespace) -> int:
    """Train; prints the summary (epochs, final loss, weights path). Invalid options: a message, exit code 2."""

    _passive_omp()
    from model.train import train

    config = config_or_none("train", lambda: train_config_from_args(args), _TRAIN_OPTION)
    if config is None:
        return 2
    s = train(args.data, args.out, config, resume=args.resume, stop_after_epochs=args.stop_after,
              device=args.device, num_threads=args.threads, progress=not args.no_progress)
    last = s["history"][-1] if s["history"] else {}
    print(json.dumps({k: s.get(k) for k in ("out_dir", "config", "epochs_done", "epochs", "global_step", "finished",
                                            "wall_s", "weights", "model_hash", "best")} | {"last_epoch": last},
                     indent=2))
    return 0


# ------------------------------------------------------------------------------------------- eval


def configure_eval(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc eval``: :class:`model.evaluate.EvalConfig`'s fields (validated by it in
    :func:`run_eval`) and the run controls ``--threads`` and ``--device``."""
    parser.add_argument("model", help="shipped model name, .safetensors path, or 'scancontext' (hand-crafted)")
    parser.add_argument("--data", required=True, help="CS-Campus3D-layout data set root")
    parser.add_argument("--out", required=True, help="folder for results.json and the PNG figures")
    parser.add_argument("--eval-set", default="heldout",
                        help="'heldout' (default), 'within' (first within-city set) or an index")
    parser.add_argument("--er-k", "--k", dest="er_k", default="auto",
                        help="ER's k (neighbourhood size), or 'auto': chosen on the within-city set (never the "
                             "held-out); --k is the older spelling")
    parser.add_argument("--er-k-grid", "--k-grid", dest="er_k_grid", default="5,10,20,30",
                        help="comma-separated candidates for --er-k auto")
    parser.add_argument("--er-k-joint", dest="er_k_joint", type=int, default=None, metavar="K",
                        help="ER's k of joint ER, the batch endpoint's (default: chosen apart from --er-k on the same "
                             "sets with --er-k auto, else --er-k); --write-card records it as calibration.joint_er_k")
    parser.add_argument("--er-k-on", dest="er_k_on", action="append", default=[], metavar="DATA[:SET]",
                        help="with --er-k auto: a validation set that chooses k (a data-set root, then a set index, "
                             "'heldout' or 'within'; default heldout); repeat it for several, scored by their mean "
                             "(default: the first within-city set of --data)")
    parser.add_argument("--aligned", action="store_true",
                        help="queries in the east/north frame of the data set (default: random seeded yaw)")
    parser.add_argument("--both", action="store_true", help="report unknown-heading and aligned queries")
    parser.add_argument("--seed", type=int, default=0, help="seed of the query yaws (>= 0)")
    parser.add_argument("--yaw-tta", type=int, default=1, metavar="R",
                        help="heading test-time augmentation: embed every query under R rotations about z and keep"
                        " the best-matching one, as /localize?yaw_tta=R does (1 = off, at most 16)")
    parser.add_argument("--no-baselines", action="store_true", help="skip KR / alpha-QE / SuperGlobal / ECN")
    parser.add_argument("--no-handcrafted", action="store_true", help="skip the hand-crafted baseline embedder")
    parser.add_argument("--also-within", action="store_true", help="also evaluate the within-city set(s)")
    parser.add_argument("--outside-margin", type=float, default=None, metavar="M",
                        help="out-of-area split: scans farther than M metres from every indexed submap centre "
                        "are outside (default 150)")
    parser.add_argument("--rerank", default=None,
                        help="the pipeline's re-ranker for the position estimate and its calibration: er, none, "
                        "alpha_qe or superglobal (default: the model card's calibration.rerank, else er); "
                        "--write-card records it, and /localize then runs it when a request names none")
    parser.add_argument("--write-card", action="store_true",
                        help="write metrics and the radius calibration into the model's JSON card")
    parser.add_argument("--threads", type=_positive_int, default=None,
                        help="torch (and FAISS) CPU threads for the run, restored after it (default: unchanged)")
    parser.add_argument("--device", default=None, help="embedding device (default: CUDA when available)")


# EvalConfig field -> the ``agloc eval`` option that sets it (the others are ``--<field with dashes>``)
_EVAL_OPTION = {"er_k": "--er-k", "er_k_grid": "--er-k-grid", "er_k_on": "--er-k-on", "rotate": "--aligned",
                "baselines": "--no-baselines", "handcrafted": "--no-handcrafted", "outside_margin_m": "--outside-margin"}


def eval_config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`model.evaluate.EvalConfig` of parsed ``agloc eval`` options (pydantic's ``ValidationError``
    on invalid values; ``--outside-margin`` left out keeps the config's default)."""
    from model.evaluate import EvalConfig

    margin = {} if args.outside_margin is None else {"outside_margin_m": args.outside_margin}
    return EvalConfig(eval_set=args.eval_set, er_k=args.er_k, er_k_grid=args.er_k_grid, er_k_on=tuple(args.er_k_on),
                      er_k_joint=args.er_k_joint, rotate=not args.aligned, both=args.both, seed=args.seed,
                      yaw_tta=args.yaw_tta, baselines=not args.no_baselines, handcrafted=not args.no_handcrafted,
                      also_within=args.also_within,
                      write_card=args.write_card, rerank=args.rerank, **margin)


def run_eval(args: argparse.Namespace) -> int:
    """Evaluate and print the table (see :func:`model.evaluate.run_full_eval`). Invalid options, or options
    that do not fit the data set (``--eval-set``, ``--er-k auto``): a message naming the option, exit code 2,
    nothing written."""
    import sys

    _passive_omp()
    from model.evaluate import ConfigDataError, run_full_eval

    config = config_or_none("eval", lambda: eval_config_from_args(args), _EVAL_OPTION)
    if config is None:
        return 2
    try:
        run_full_eval(args.model, args.data, args.out, config, threads=args.threads, device=args.device)
    except ConfigDataError as exc:
        print(f"agloc eval: error: {option_name(exc.field, _EVAL_OPTION)}: {exc}", file=sys.stderr)
        return 2
    return 0


# ------------------------------------------------------------------------------------- model info


def configure_info(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc model info``."""
    parser.add_argument("--config", default="small", choices=NETWORK_PRESETS,
                        help="network preset")
    parser.add_argument("--weights", default=None, help="also show the card of a model (name or .safetensors path)")


def _trained(card: dict) -> str:
    """How a model card says its network was trained (an ensemble: its members, one line)."""
    if "members" in card:
        return "ensemble of " + ", ".join(f"{m.get('name')} (seed {(m.get('training') or {}).get('train_seed')}, "
                                          f"{(m.get('training') or {}).get('epochs')} epochs)" for m in card["members"])
    t = card.get("training", {})
    return f"trained {t.get('epochs')} epochs / {t.get('steps')} steps, ssl {t.get('ssl')}"


def run_info(args: argparse.Namespace) -> int:
    """Print the architecture summary with the parameter count (and a model card's headline)."""
    _passive_omp()
    from model.network.config import describe, get_config

    print(describe(get_config(args.config)))
    if args.weights:
        from model.embed import Embedder

        e = Embedder.load(args.weights, device="cpu")
        card = e.card
        print(f"model {e.name}: hash {e.model_hash[:16]}, parameters {card.get('parameters')}, " + _trained(card))
        if e.config.members:
            print(describe(e.config))
        if card.get("metrics"):
            print(json.dumps(card["metrics"], indent=2)[:4000])
    return 0


# --------------------------------------------------------------------------------- model ensemble


def configure_ensemble(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``agloc model ensemble``: the members, the data set, ``--out`` and
    :class:`model.ensemble.EnsembleConfig`'s fields."""
    parser.add_argument("members", nargs="+", help="trained models (shipped names or .safetensors paths), 2 or more")
    parser.add_argument("--data", required=True, help="data set whose training submaps the projection is fitted on")
    parser.add_argument("--out", required=True, help="weights path to write (.safetensors; its card beside it)")
    parser.add_argument("--name", default=None, help="the model's name (default polar_ensemble)")
    parser.add_argument("--sample", type=int, default=None, help="training submaps of each kind (default 3000)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the sample and the headings (default 0)")
    parser.add_argument("--descriptor-dim", type=int, default=None, help="descriptor size (default 256)")
    parser.add_argument("--member-weights", default=None, metavar="W,W,...",
                        help="one weight per member, in order: the inner product is the weighted mean of the "
                        "members' cosines (default: all equal)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")


def run_ensemble(args: argparse.Namespace) -> int:
    """Build the ensemble; prints its card's ``ensemble`` block. Bad options or members: a message, exit code 2."""
    import sys

    _passive_omp()
    import torch

    from model.ensemble import EnsembleConfig, build_ensemble

    fields = {k: getattr(args, k) for k in ("name", "sample", "seed", "descriptor_dim") if getattr(args, k) is not None}
    if args.member_weights is not None:
        fields["member_weights"] = tuple(w.strip() for w in args.member_weights.split(","))
    config = config_or_none("model ensemble", lambda: EnsembleConfig(**fields), {"member_weights": "--member-weights"})
    if config is None:
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    command = "agloc model ensemble " + " ".join(sys.argv[3:]) if sys.argv[1:3] == ["model", "ensemble"] else ""
    try:
        block = build_ensemble(args.members, args.data, args.out, config, command=command)
    except (ValueError, FileNotFoundError) as exc:
        print(f"agloc model ensemble: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(block, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover - the older entry point, gone: say what replaces it
    import sys

    sys.exit("python -m model.commands is gone; use: agloc train | agloc eval | agloc model info")
