"""Surface reconstruction over several draws of every cloud: the targets of `reconstruct.py`,
judged on the mean over seeds instead of one draw.

`reconstruct.py` samples each cloud once (base seed 0). A cloud's Chamfer distance moves with
the draw (which points, which noise) by more than the margins it is judged on: homer at 0.6%
noise came out at 1.014 times Open3D's pipeline's distance on seed 0 and 0.94-0.96 times on
seeds 1-3. This script draws every cloud with base seeds 0, 1, ... (seed 0 is
`reconstruct.py`'s draw, and gives its (a), (b) and (c) to the digit) and runs, as
`reconstruct.py` does:

* (a) dipole-rs: `dipole_rs.orient` with ``turn_normals=False``, reconstructed with
  ``refit_normals=True`` (as `dipole_rs.reconstruct(points)` does),
* (b) the true normals (the mesh's face normals at the samples),
* (c) Open3D: PCA normals + Hoppe MST with dipole-rs's `auto_k`, both global signs
  reconstructed and the better mesh kept.

Per cloud it reports the mean of each over the seeds, (a)/(b) and (a)/(c) of the means, and on
how many seeds (a) beat (c); the targets are then: the mean over clouds of (a)/(b) at most
1.10, and (a) below (c) on every noisy cloud, both on the means over the seeds.

    python bench/reconstruct_seeds.py                    # 8 meshes x 3 conditions x 5 seeds, 15k points
    python bench/reconstruct_seeds.py --seeds 5 --conditions noisy-0.6 --meshes homer
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the working tree's python/ first on sys.path)
import reconstruct as bench  # noqa: E402

import dipole_rs  # noqa: E402  (the working tree's, after common)

KINDS = ("dipole", "truth", "open3d")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", help=f"comma-separated mesh stems (default: {','.join(bench.MESHES)})")
    ap.add_argument("--conditions", help=f"comma-separated, from {','.join(bench.ALL_CONDITIONS)} "
                                         f"(default: {','.join(bench.CONDITIONS)})")
    ap.add_argument("--seeds", type=int, default=5, help="base seeds 0 .. SEEDS-1 (default 5)")
    ap.add_argument("--n", type=int, default=15_000, help="points per cloud (default 15000)")
    ap.add_argument("--name", default="reconstruct-seeds", help="result file stem (default reconstruct-seeds)")
    args = ap.parse_args(argv)
    args.meshes = args.meshes.split(",") if args.meshes else list(bench.MESHES)
    args.conditions = args.conditions.split(",") if args.conditions else list(bench.CONDITIONS)
    bad = [c for c in args.conditions if c not in bench.ALL_CONDITIONS]
    if bad:
        ap.error(f"unknown conditions {bad}; choose from {list(bench.ALL_CONDITIONS)}")
    if args.seeds < 1:
        ap.error("--seeds must be at least 1")
    return args


def _chamfer(result):
    return result.get("chamfer")


def draw(name, mesh, cond, n, base):
    """(a), (b), (c) Chamfer distances of one draw of one cloud (None where a run failed)."""
    truth = bench.TrueSurface(mesh, common.stable_seed(name, "truth-samples", base=base))
    noise, density = bench.ALL_CONDITIONS[cond]
    points, true_normals = common.cloud(mesh, n, noise, density, common.stable_seed(name, cond, n, base=base))
    chamfer_seed = common.stable_seed(name, cond, "chamfer", base=base)
    k = dipole_rs.auto_k(points)
    oriented = dipole_rs.orient(points, turn_normals=False)
    out = {"dipole": _chamfer(bench.run_case(points, oriented, truth, chamfer_seed, 1, refit_normals=True)),
           "truth": _chamfer(bench.run_case(points, true_normals, truth, chamfer_seed, 1)),
           "outward": common.outward(oriented, true_normals)}
    try:
        open3d = common.open3d_orient(points, k=k, knn=k)
    except Exception as exc:  # noqa: BLE001 - a failure is a result (Qhull refuses flat clouds)
        out["open3d"], out["open3d_error"] = None, f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"
    else:
        both = [_chamfer(bench.run_case(points, s * open3d, truth, chamfer_seed, 1)) for s in (1.0, -1.0)]
        both = [c for c in both if c is not None]
        out["open3d"] = min(both) if both else None
    return out


def evaluate(args):
    rows = []
    for name in args.meshes:
        mesh = common.load_mesh(name)
        for cond in args.conditions:
            draws = []
            for base in range(args.seeds):
                draws.append(draw(name, mesh, cond, args.n, base))
                d = draws[-1]
                print(f"{name:>12s} {cond:<10s} seed {base}: dipole {_milli(d['dipole'])} truth {_milli(d['truth'])} "
                      f"open3d {_milli(d['open3d'])}", flush=True)
            rows.append(_row(name, cond, mesh, draws))
    return rows


def _row(name, cond, mesh, draws):
    row = {"name": name, "condition": cond, "closed": bool(mesh.is_watertight), "held_out": name in common.HELD_OUT,
           "draws": draws}
    for kind in KINDS:
        values = [d[kind] for d in draws]
        row[kind] = float(np.mean(values)) if all(v is not None for v in values) else None
    row["ratio_truth"] = None if None in (row["dipole"], row["truth"]) else row["dipole"] / row["truth"]
    row["ratio_open3d"] = None if None in (row["dipole"], row["open3d"]) else row["dipole"] / row["open3d"]
    # Open3D failing where dipole-rs has a surface counts as a win (as in reconstruct.py).
    row["wins"] = sum(1 for d in draws if d["dipole"] is not None and (d["open3d"] is None or d["dipole"] < d["open3d"]))
    return row


def summarise(rows, seeds):
    ratios = [r["ratio_truth"] for r in rows if r["ratio_truth"] is not None]
    noisy = [r for r in rows if bench.ALL_CONDITIONS[r["condition"]][0] > 0]
    better = [r for r in noisy if r["dipole"] is not None and (r["open3d"] is None or r["dipole"] < r["open3d"])]
    first = [r["draws"][0] for r in rows]
    first_ratios = [d["dipole"] / d["truth"] for d in first if d["dipole"] is not None and d["truth"] is not None]
    return {
        "seeds": seeds,
        "clouds": len(rows),
        "mean_ratio_truth": float(np.mean(ratios)) if ratios else None,
        "target_ratio_met": bool(ratios) and float(np.mean(ratios)) <= bench.TARGET_RATIO,
        "noisy_clouds": len(noisy),
        "noisy_better_than_open3d": len(better),
        "noisy_not_better": [f"{r['name']} {r['condition']}" for r in noisy if r not in better],
        "target_open3d_met": len(noisy) > 0 and len(better) == len(noisy),
        "noisy_draws_won": sum(r["wins"] for r in noisy),
        "noisy_draws": len(noisy) * seeds,
        "seed0_mean_ratio_truth": float(np.mean(first_ratios)) if first_ratios else None,
    }


def _milli(x):
    return "—" if x is None else f"{x * 1e3:.3f}"


def markdown(rows, summary, args, env):
    headers = ["mesh", "condition", "(a) dipole-rs", "(b) truth", "(c) Open3D", "(a)/(b)", "(a)/(c)",
               "(a) beat (c)", "(a)/(c) per seed"]
    table = []
    for r in rows:
        name = r["name"] + (" †" if r["held_out"] else "") + ("" if r["closed"] else " (open)")
        per_seed = ", ".join("—" if d["dipole"] is None or d["open3d"] is None else f"{d['dipole'] / d['open3d']:.3f}"
                             for d in r["draws"])
        table.append([name, r["condition"], _milli(r["dipole"]), _milli(r["truth"]), _milli(r["open3d"]),
                      common.fmt(r["ratio_truth"], 3), common.fmt(r["ratio_open3d"], 3),
                      f"{r['wins']} of {len(r['draws'])}", per_seed])
    s = summary
    line = (f"Over base seeds 0-{s['seeds'] - 1} ({s['seeds']} draws of each cloud, means per cloud): mean (a)/(b) "
            f"over the {s['clouds']} clouds **{common.fmt(s['mean_ratio_truth'], 4)}** (target at most "
            f"{bench.TARGET_RATIO:.2f}: {'met' if s['target_ratio_met'] else 'missed'}; seed 0 alone "
            f"{common.fmt(s['seed0_mean_ratio_truth'], 4)}); dipole-rs beats Open3D's pipeline on "
            f"**{s['noisy_better_than_open3d']} of {s['noisy_clouds']}** noisy clouds by the mean distance (target: "
            f"all; {'met' if s['target_open3d_met'] else 'missed: ' + ', '.join(s['noisy_not_better'])}), on "
            f"{s['noisy_draws_won']} of {s['noisy_draws']} noisy draws one by one.")
    notes = (f"{args.n} points per cloud; base seed 0 is `bench/reconstruct.py`'s draw. Columns as there: "
             "(a) `dipole_rs.orient(points, turn_normals=False)` reconstructed with `refit_normals=True`, (b) the "
             "mesh's face normals, (c) Open3D PCA normals + `orient_normals_consistent_tangent_plane` with "
             "`auto_k`, the better of its two global signs; Chamfer distance x1e-3 of the diagonal, the mean over "
             "the draws (lower is better). † held-out mesh; (open): the true mesh is not closed.")
    full = "\n".join([f"# Surface reconstruction over several draws (`python bench/{Path(__file__).name}`)", "",
                      common.environment_line(env), "", line, "",
                      common.md_table(headers, table, ["l", "l"] + ["r"] * (len(headers) - 2)), "", notes])
    readme = line + "\nPer cloud: `bench/results/reconstruct-seeds.md`."
    return full, readme


def main(argv=None):
    args = parse_args(argv)
    env = common.environment()
    print(common.environment_line(env))
    t0 = time.perf_counter()
    rows = evaluate(args)
    summary = summarise(rows, args.seeds)
    full, readme = markdown(rows, summary, args, env)
    raw = {"environment": env, "args": vars(args), "summary": summary, "rows": rows,
           "seconds": time.perf_counter() - t0}
    if args.name == "reconstruct-seeds":
        common.publish(args.name, full, readme, raw)
    else:
        print(f"wrote {common.write_result(args.name, full, raw).relative_to(common.REPO)}")
    print(summary)


if __name__ == "__main__":
    main()
