"""Write the retrieval figures of several ``agloc eval`` runs into a model card's ``metrics``.

``agloc eval --write-card`` writes one evaluation set's figures (and the calibration); a card reports every
set of the data plan apart. This reads each run's ``results.json`` and sets ``card["metrics"][<set>]`` to its
AR@1, AR@5, AR@20, AR@1 %, mAP (fractions) per ranking, with the set's name, heading (and the test-time rotations,
``yaw_tta``, when more than one), ER ``k``, sizes and the chance level (``k``: single-query ER's, ``joint_k``: joint ER's); the other keys of the card are kept.

    .venv/bin/python tools/card_metrics.py model/weights/polar.json runs/eval-polar-0 runs/eval-polar-1 ... \
        --note "agloc eval polar --data data/ds-plan1 --eval-set {0,1,2} --er-k 10"

With ``--ablation NAME`` the runs evaluate another model (one model for all of them, not the card's): its
figures go to ``card["ablation"][NAME]`` with its model hash and the note, and ``metrics`` stays as it was.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

FIGURES = ("AR@1", "AR@5", "AR@1%", "mAP")


def set_metrics(results: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """``(key, metrics)`` of one ``results.json``: key ``<set name>_<role>`` (e.g. ``va01_heldout``)."""
    (run,) = results["runs"].values()
    name = run["eval_set_name"]
    key = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_").replace("_held_out_city", "_heldout")
    out: dict[str, Any] = {"eval_set": name, "heading": run["heading"], "k": run["k"], "joint_k": run["joint_k"],
                           "n_queries": run["n_queries"], "n_database": run["n_database"]}
    if int(run.get("yaw_tta", 1)) > 1:
        out["yaw_tta"] = int(run["yaw_tta"])
    for method, m in run["methods"].items():
        out[method] = {f: round(float(m[f]), 4) for f in FIGURES} | {"AR@20": round(float(m["curve"][19]), 4)}
    first = next(iter(run["methods"].values()))
    out["chance"] = {"AR@1": round(float(first["chance_AR@1"]), 4), "AR@5": round(float(first["chance_AR@5"]), 4)}
    return key, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("card", type=Path, help="model card (JSON beside the weights)")
    ap.add_argument("runs", nargs="+", type=Path, help="agloc eval --out folders (results.json in each)")
    ap.add_argument("--note", required=True, help="how the figures were made (the commands)")
    ap.add_argument("--ablation", default=None, metavar="NAME",
                    help="the runs evaluate another model: write its figures to the card's ablation[NAME]")
    args = ap.parse_args(argv)
    card = json.loads(args.card.read_text())
    metrics: dict[str, Any] = {"note": args.note}
    hashes = set()
    for folder in args.runs:
        results = json.loads((folder / "results.json").read_text())
        hashes.add(results["model_hash"])
        key, m = set_metrics(results)
        metrics[key] = m
    if args.ablation is None and hashes != {card["model_hash"]}:
        raise SystemExit(f"the runs evaluated {sorted(h[:12] for h in hashes)}, the card is {card['model_hash'][:12]}")
    if args.ablation is not None and (len(hashes) != 1 or card["model_hash"] in hashes):
        raise SystemExit(f"an ablation's runs evaluate one model other than the card's, not {sorted(h[:12] for h in hashes)}")
    if args.ablation is None:
        card["metrics"] = metrics
    else:
        note = metrics.pop("note")
        card.setdefault("ablation", {})[args.ablation] = {"metrics": metrics, "model_hash": hashes.pop(), "note": note}
    args.card.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    where = "metrics" if args.ablation is None else f"ablation[{args.ablation!r}]"
    print(f"{args.card}: {where} of {len(args.runs)} sets ({', '.join(k for k in metrics if k != 'note')})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
