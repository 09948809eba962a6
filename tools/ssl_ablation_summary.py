"""SSL vs none, 3 seeds per arm (tools/ssl_ablation.sh): mean ± sd per evaluation set (unknown heading, initial
ranking and ER joint), written to runs/ssl-ablation/summary.json; ``--card`` also writes it into the shipped card's
``ablation`` section."""
import json
import statistics as st
import sys
from pathlib import Path

A = Path(__file__).resolve().parents[1] / "runs" / "ssl-ablation"
SETS = {"eval-set0": "va01 (validation)", "eval-set1": "held-out suburban os128", "eval-set2": "held-out industrial livox",
        "eval-large": "large held-out town (11,130 tiles)"}
out = {"runs": {}, "summary": {}}
for arm in ("ssl", "nossl"):
    for s in (0, 1, 2):
        r = A / f"{arm}-s{s}"
        for d, name in SETS.items():
            f = r / d / "results.json"
            if not f.is_file():
                continue
            run = json.loads(f.read_text())["runs"]["heldout_unknown_heading"]["methods"]
            row = {}
            for m in ("initial", "er_joint"):
                x = run[m]
                row[m] = {"AR@1": x["AR@1"], "AR@5": x["AR@5"], "AR@20": x["curve"][19], "AR@1%": x["AR@1%"],
                          "mAP": x["mAP"]}
            out["runs"].setdefault(f"{arm}-s{s}", {})[name] = row
print(f"{'set':36} {'ranking':9} {'metric':6} {'SSL mean ± sd':>16} {'none mean ± sd':>16}  seeds")
for name in SETS.values():
    for m in ("initial", "er_joint"):
        for k in ("AR@1", "AR@5", "AR@20", "AR@1%"):
            cells, summ = [], {}
            for arm in ("ssl", "nossl"):
                v = [100 * out["runs"][f"{arm}-s{s}"][name][m][k] for s in (0, 1, 2)
                     if name in out["runs"].get(f"{arm}-s{s}", {})]
                mean = st.mean(v) if v else float("nan")
                sd = st.stdev(v) if len(v) > 1 else float("nan")
                cells.append(f"{mean:6.1f} ± {sd:4.1f}")
                summ[arm] = {"mean": round(mean, 2), "sd": round(sd, 2), "n": len(v), "values": [round(x, 2) for x in v]}
            out["summary"].setdefault(name, {}).setdefault(m, {})[k] = summ
            print(f"{name:36} {m:9} {k:6} {cells[0]:>16} {cells[1]:>16}  {summ['ssl']['n']}/{summ['nossl']['n']}")
(A / "summary.json").write_text(json.dumps(out, indent=1, sort_keys=True))

if "--card" in sys.argv[1:]:
    card_path = A.parents[1] / "model" / "weights" / "small.json"
    card = json.loads(card_path.read_text())
    ab = card.setdefault("ablation", {})  # its "note", the reading of these figures, is written by hand
    ab.update({
        "command": ("tools/ssl_ablation.sh: agloc train data/ds-plan1-train --out runs/ssl-ablation/{arm}-s{seed} "
                    "--config small --init <previous small> [--no-ssl] --hard-negatives 4 --lr 3e-4 --batch-queries 8 "
                    "--epochs 4 --steps-per-epoch 225 --seed {seed} --threads 1; agloc eval --er-k 10 per set"),
        "metrics_in_percent": "mean, sd, n and the three values per arm, unknown heading; sets: validation va01, "
                              "held-out suburban os128, held-out industrial livox, large held-out town (ds-large)",
        "summary": out["summary"],
        "train_wall_s": {r.name: json.loads((r / "final.json").read_text())["training"]["wall_time_s"]
                         for r in sorted(A.glob("*-s?"))},
    })
    ab.pop("runs", None)
    card_path.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n")
    print("card updated:", card_path)
