"""Calibration of the per-point confidence that `orient(..., return_confidence=True)` returns.

On the clouds of bench/accuracy.py (every mesh of data/meshes clean / noisy-0.3 / noisy-0.6,
every thin shape clean and noisy), dipole-rs orients with its defaults and returns a confidence
per point. A confidence is useful when it sorts the points: the sure ones are right and the
wrong ones are among the least sure. Reported, pooled over the points of each condition and of
all clouds:

* precision at 0.9: the share of points with confidence >= 0.9 whose normal points outward
  (target >= 0.99), and how many points reach 0.9;
* the share of all wrong points that lie in the bottom 5% by confidence (target >= 0.5), and,
  for scale, the 5% a confidence that knew nothing would put there.

    python bench/confidence.py            # everything, 10k points a cloud
    python bench/confidence.py --quick    # 3 meshes, 2 thin shapes, 5k points
    python bench/confidence.py --seeds 0,1,2,3,4
                                          # the figures over all clouds per draw (base seed),
                                          # confidence-seeds.md; not the README

One draw of the clouds is not the clouds: `--seeds` repeats the whole set for several base seeds
(seed 0 is the default run's draw) and reports the pooled figures of each draw and their range.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy  # noqa: E402
import common  # noqa: E402
from common import fmt, fmt_seconds  # noqa: E402

import dipole_rs  # noqa: E402

SURE = 0.9
BOTTOM = 0.05


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-network", action="store_true", help="network off (default: the library default, on)")
    ap.add_argument("--seeds", help="comma-separated base seeds: the pooled figures per draw (confidence-seeds.md)")
    args = ap.parse_args(argv)
    cloud_args = accuracy.parse_args(
        (["--quick"] if args.quick else []) + ["--n", str(args.n if not args.quick else 5000), "--seed", str(args.seed)]
    )
    return args, cloud_args


def calibration(confidence, wrong):
    """Pooled figures for one set of points."""
    sure = confidence >= SURE
    bottom = confidence <= np.quantile(confidence, BOTTOM) if len(confidence) else confidence.astype(bool)
    return {
        "points": int(len(confidence)),
        "wrong": int(wrong.sum()),
        "outward": float(1 - wrong.mean()) if len(wrong) else None,
        "sure_share": float(sure.mean()) if len(sure) else None,
        "precision_at_sure": float(1 - wrong[sure].mean()) if sure.any() else None,
        "wrong_in_bottom": float(wrong[bottom].sum() / wrong.sum()) if wrong.any() else None,
        "mean_confidence_right": float(confidence[~wrong].mean()) if (~wrong).any() else None,
        "mean_confidence_wrong": float(confidence[wrong].mean()) if wrong.any() else None,
    }


def evaluate(cloud_args, network):
    """``(pooled, rows)``: per set (condition, and "all") the confidences and wrong masks of
    its clouds, and a row of figures per cloud."""
    pooled, rows = {}, []
    for kind, name, cond, mesh, points, truth, extra in accuracy.clouds(cloud_args):
        result, seconds = common.timed(dipole_rs.orient_detailed, points, network=network)
        wrong = np.einsum("ij,ij->i", result.normals, truth) <= 0
        conf = result.confidence.astype(np.float64)
        row = {"name": name, "condition": cond, "held_out": name in common.HELD_OUT, "seconds": seconds,
               **calibration(conf, wrong)}
        rows.append(row)
        for key in (cond, "all"):
            pooled.setdefault(key, ([], []))
            pooled[key][0].append(conf)
            pooled[key][1].append(wrong)
        print(f"{name:>16s} {cond:<10s} outward {row['outward']:.4f}  >=0.9: {row['sure_share']:.2f} of points, "
              f"precision {fmt(row['precision_at_sure'], 4)}  wrong in bottom 5%: {fmt(row['wrong_in_bottom'], 2)}",
              flush=True)
    return pooled, rows


def over_seeds(args, env):
    """The pooled figures over all clouds for each base seed of ``args.seeds``."""
    seeds = [int(s) for s in args.seeds.split(",")]
    summaries = {}
    for seed in seeds:
        _, cloud_args = parse_args((["--quick"] if args.quick else []) + ["--seed", str(seed), "--n", str(args.n)])
        pooled, _ = evaluate(cloud_args, not args.no_network)
        summaries[seed] = {key: calibration(np.concatenate(c), np.concatenate(w)) for key, (c, w) in pooled.items()}
        s = summaries[seed]["all"]
        print(f"seed {seed}: right among the sure {s['precision_at_sure']:.4f}, wrong in the bottom 5% "
              f"{s['wrong_in_bottom']:.3f}", flush=True)
    headers = ["base seed", "outward", f"share with confidence >= {SURE}", "right among them",
               "wrong points in the bottom 5%"]
    table = [[seed, fmt(s["all"]["outward"], 4), fmt(s["all"]["sure_share"], 3), fmt(s["all"]["precision_at_sure"], 4),
              fmt(s["all"]["wrong_in_bottom"], 3)] for seed, s in summaries.items()]
    precision = [s["all"]["precision_at_sure"] for s in summaries.values()]
    bottom = [s["all"]["wrong_in_bottom"] for s in summaries.values()]
    met = min(precision) >= 0.99 and min(bottom) >= 0.5
    line = (f"Over base seeds {args.seeds} ({len(seeds)} draws of every cloud of `bench/confidence.py`, pooled per "
            f"draw): right among the points with confidence >= {SURE} {min(precision):.4f}-{max(precision):.4f} "
            f"(target >= 0.99), wrong points in the bottom 5% {min(bottom):.3f}-{max(bottom):.3f} (target >= 0.5): "
            f"{'met on every draw' if met else 'missed on some draw'}.")
    markdown = "\n".join([f"# Confidence over several draws (`python bench/confidence.py --seeds {args.seeds}`)", "",
                          common.environment_line(env), "", line, "", common.md_table(headers, table)])
    common.write_result("confidence-seeds", markdown, {"seeds": seeds, "summaries": summaries, "environment": env})
    print(line)


def main(argv=None):
    args, cloud_args = parse_args(argv)
    env = common.environment()
    if args.seeds:
        return over_seeds(args, env)
    pooled, rows = evaluate(cloud_args, not args.no_network)
    order = [key for key in pooled if key != "all"] + ["all"]
    summary = {key: calibration(np.concatenate(pooled[key][0]), np.concatenate(pooled[key][1])) for key in order}
    headers = ["points of", "clouds", "outward", f"share with confidence >= {SURE}", "right among them",
               "wrong points in the bottom 5%", "mean confidence right / wrong"]
    counts = {}
    for r in rows:
        counts[r["condition"]] = counts.get(r["condition"], 0) + 1
    counts["all"] = len(rows)
    table = []
    for key, s in summary.items():
        label = f"**{key}**" if key == "all" else key
        table.append([label, counts[key], fmt(s["outward"], 4), fmt(s["sure_share"], 3), fmt(s["precision_at_sure"], 4),
                      fmt(s["wrong_in_bottom"], 3),
                      f"{fmt(s['mean_confidence_right'], 3)} / {fmt(s['mean_confidence_wrong'], 3)}"])
    everything = summary["all"]
    note = (
        f"{cloud_args.n if not args.quick else 5000} points per cloud (the clouds of bench/accuracy.py), dipole-rs "
        f"{'network off' if args.no_network else 'defaults (network on)'}; figures pooled over the points of each set. "
        f"Targets: right among the sure points >= 0.99 ({fmt(everything['precision_at_sure'], 4)} over all), "
        f"wrong points in the bottom 5% by confidence >= 0.5 ({fmt(everything['wrong_in_bottom'], 3)}; a confidence "
        f"that knew nothing would put 0.05 there). {common.environment_line(env)}"
    )
    markdown = common.md_table(headers, table) + "\n\n" + note
    per_cloud = common.md_table(
        ["cloud", "condition", "outward", "share >= 0.9", "right among them", "wrong in bottom 5%", "time"],
        [[r["name"] + (" †" if r["held_out"] else ""), r["condition"], fmt(r["outward"], 4), fmt(r["sure_share"], 3),
          fmt(r["precision_at_sure"], 4), fmt(r["wrong_in_bottom"], 2), fmt_seconds(r["seconds"])] for r in rows],
    )
    name = "confidence-quick" if args.quick else "confidence"
    raw = {"summary": summary, "rows": rows, "environment": env}
    if args.quick:
        common.write_result(name, markdown + "\n\n" + per_cloud, raw)
    else:
        common.publish(name, markdown + "\n\n" + per_cloud, readme_markdown=markdown, raw=raw)


if __name__ == "__main__":
    main()
