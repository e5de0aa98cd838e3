"""Where a reconstruction's distance comes from: signs, directions and points, each apart.

`reconstruct.py` scores `dipole_rs.reconstruct` with dipole-rs's normals against the true ones
and Open3D's. On a noisy cloud three things separate them, and this script takes them apart:

* the **signs**: every kind of normals is given the true signs here (the rows "own signs" keep
  dipole-rs's orientation and Open3D's MST, with its better global sign, as `reconstruct.py`
  does),
* the **directions**: dipole-rs's refitted normals (`refit_directions`, as `reconstruct` refits
  them: within 32 degrees, or 46 on a cloud measuring 0.38 spacings of noise or more), Open3D's PCA normals over the k dipole-rs picks (`auto_k`), the true normals,
* the **points**: a noisy cloud is moved onto a smooth surface before Poisson
  (`denoise_points`), and that projection weighs each neighbour by its normal, so each kind of
  normals gives other points (dipole-rs's always by the 32-degree refit, as `reconstruct`).

Each kind's samples and normals come from `dipole_rs.reconstruct.poisson_inputs`, the steps of
`reconstruct` before Poisson, so this script follows whatever `reconstruct` does.

Every kind of normals is reconstructed on every kind of points (3 x 3), with the settings of
`reconstruct` otherwise (its screening weight from the noise left in the points). The score is
`reconstruct.py`'s: the symmetric Chamfer distance to the true mesh, x1e-3 of its diagonal.
The table's rows are whose points, its columns whose normals; the diagonal with dipole-rs's
normals is `reconstruct.py`'s (a') and the true normals' its (b).

    python bench/reconstruct_split.py                          # 8 meshes x 2 noise levels, 15k points
    python bench/reconstruct_split.py --meshes homer --conditions noisy-0.6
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
from dipole_rs.reconstruct import poisson_inputs  # noqa: E402

KINDS = ("dipole-rs", "open3d", "truth")
CONDITIONS = ("noisy-0.3", "noisy-0.6")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", help=f"comma-separated mesh stems (default: {','.join(bench.MESHES)})")
    ap.add_argument("--conditions", help=f"comma-separated noisy conditions (default: {','.join(CONDITIONS)})")
    ap.add_argument("--n", type=int, default=15_000, help="points per cloud (default 15000)")
    ap.add_argument("--seed", type=int, default=0, help="base seed (default 0, as reconstruct.py's)")
    ap.add_argument("--name", default="reconstruct-split", help="result file stem (default reconstruct-split)")
    args = ap.parse_args(argv)
    args.meshes = args.meshes.split(",") if args.meshes else list(bench.MESHES)
    args.conditions = args.conditions.split(",") if args.conditions else list(CONDITIONS)
    bad = [c for c in args.conditions if c not in bench.ALL_CONDITIONS or bench.ALL_CONDITIONS[c][0] == 0]
    if bad:
        ap.error(f"not noisy conditions: {bad}; choose from "
                 f"{[c for c, (noise, _) in bench.ALL_CONDITIONS.items() if noise > 0]}")
    return args


def _true_signs(normals, truth):
    return normals * np.where(np.einsum("ij,ij->i", normals, truth) < 0, -1.0, 1.0)[:, None]


def _chamfer(points, normals, truth, seed, **options):
    mesh = dipole_rs.reconstruct(points, normals, threads=1, **options)
    return float(truth.chamfer(mesh, seed)[0])


def evaluate(args):
    rows = []
    for name in args.meshes:
        mesh = common.load_mesh(name)
        truth = bench.TrueSurface(mesh, common.stable_seed(name, "truth-samples", base=args.seed))
        for cond in args.conditions:
            noise, density = bench.ALL_CONDITIONS[cond]
            points, true_normals = common.cloud(mesh, args.n, noise, density,
                                                common.stable_seed(name, cond, args.n, base=args.seed))
            seed = common.stable_seed(name, cond, "chamfer", base=args.seed)
            k = dipole_rs.auto_k(points)
            oriented = dipole_rs.orient(points, turn_normals=False)
            try:
                open3d = common.open3d_orient(points, k=k, knn=k)
            except Exception as exc:  # noqa: BLE001 - Open3D's MST (Qhull) refuses some flat clouds
                print(f"{name:>12s} {cond:<10s} Open3D failed ({type(exc).__name__}): its columns are left out", flush=True)
                open3d = None
            kinds = KINDS if open3d is not None else tuple(k for k in KINDS if k != "open3d")
            # Each kind's samples and normals as `reconstruct` hands them to Poisson
            # (`poisson_inputs`), every sign true: dipole-rs's normals refitted (as `reconstruct`
            # does with its own orientation), the others' as they are; each denoised by its own.
            given = {"dipole-rs": _true_signs(oriented, true_normals),
                     "open3d": None if open3d is None else _true_signs(open3d, true_normals),
                     "truth": true_normals}
            inputs = {kind: poisson_inputs(points, given[kind], refit_normals=kind == "dipole-rs", denoise=True)
                      for kind in kinds}
            samples = {kind: inputs[kind][0] for kind in kinds}
            normals = {kind: inputs[kind][1] for kind in kinds}
            grid = {by: {kind: (_chamfer(samples[by], normals[kind], truth, seed, refit_normals=False, denoise=False)
                                if kind in kinds and by in kinds else None)
                         for kind in KINDS} for by in KINDS}
            own = {"dipole-rs": _chamfer(points, oriented, truth, seed, refit_normals=True),
                   "open3d": None if open3d is None else min(_chamfer(points, s * open3d, truth, seed)
                                                             for s in (1.0, -1.0))}
            wrong = {"dipole-rs": 1.0 - common.outward(oriented, true_normals),
                     "open3d": None if open3d is None else 1.0 - common.sign_free(common.outward(open3d, true_normals))}
            row = {"name": name, "condition": cond, "k": k, "grid": grid, "own_signs": own, "wrong_signs": wrong}
            rows.append(row)
            print(f"{name:>12s} {cond:<10s} " + " | ".join(
                f"points by {by}: " + " ".join(f"{kind} {_milli(grid[by][kind])}" for kind in KINDS) for by in KINDS)
                + f" | own signs: dipole-rs {_milli(own['dipole-rs'])} open3d {_milli(own['open3d'])}", flush=True)
    return rows


def _milli(x):
    return "—" if x is None else f"{x * 1e3:.4f}"


def _percent(x):
    return "—" if x is None else f"{100 * x:.2f}%"


def summarise(rows):
    def mean_ratio(by, kind):
        ratios = [r["grid"][by][kind] / r["grid"]["dipole-rs"]["dipole-rs"] for r in rows if r["grid"][by][kind] is not None]
        return float(np.mean(ratios)) if ratios else None

    return {
        "clouds": len(rows),
        # ratios to dipole-rs's normals on dipole-rs's points, every sign true
        "mean_ratio": {f"{kind} normals on {by} points": mean_ratio(by, kind) for by in KINDS for kind in KINDS},
        "open3d_normals_better_on_dipole_points": [
            f"{r['name']} {r['condition']}" for r in rows
            if r["grid"]["dipole-rs"]["open3d"] is not None and r["grid"]["dipole-rs"]["open3d"] < r["grid"]["dipole-rs"]["dipole-rs"]],
        "own_signs_open3d_better": [
            f"{r['name']} {r['condition']}" for r in rows
            if r["own_signs"]["open3d"] is not None and r["own_signs"]["open3d"] < r["own_signs"]["dipole-rs"]],
    }


def markdown(rows, summary, env):
    headers = ["mesh", "condition", "points by", "dipole-rs normals", "Open3D normals", "true normals",
               "own signs: dipole-rs", "own signs: Open3D", "wrong signs: dipole-rs", "wrong signs: Open3D"]
    table = []
    for r in rows:
        for i, by in enumerate(KINDS):
            tail = ([_milli(r["own_signs"][k]) for k in ("dipole-rs", "open3d")]
                    + [_percent(r["wrong_signs"][k]) for k in ("dipole-rs", "open3d")]) if i == 0 else [""] * 4
            table.append([r["name"] if i == 0 else "", r["condition"] if i == 0 else "", by,
                          *(_milli(r["grid"][by][kind]) for kind in KINDS), *tail])
    means = [[by, *("—" if (x := summary["mean_ratio"][f"{kind} normals on {by} points"]) is None else f"{x:.4f}"
                    for kind in KINDS)] for by in KINDS]
    lines = [common.environment_line(env), "",
             "# Reconstruction distance split into signs, directions and points", "",
             "Symmetric Chamfer distance to the true mesh, x1e-3 of its diagonal (`bench/reconstruct_split.py`; "
             "15k points). Rows of each cloud: whose normals weighted the denoising (whose points); columns: "
             "whose normals Poisson gets. Every sign true, except in the two \"own signs\" columns "
             "(dipole-rs's orientation, Open3D's MST with its better global sign). A dash: Open3D's MST "
             "failed (its Qhull refuses some flat clouds); the mean ratios are over the clouds it oriented.", "",
             common.md_table(headers, table, ["l", "l", "l"] + ["r"] * 7), "",
             "Mean ratio to dipole-rs's normals on dipole-rs's points (every sign true):", "",
             common.md_table(["points by", "dipole-rs normals", "Open3D normals", "true normals"], means), "",
             f"Open3D's normals better than dipole-rs's on dipole-rs's points: "
             f"{', '.join(summary['open3d_normals_better_on_dipole_points']) or 'none'}.",
             f"With their own signs, Open3D's pipeline better: {', '.join(summary['own_signs_open3d_better']) or 'none'}."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    args = parse_args(argv)
    env = common.environment()
    print(common.environment_line(env))
    t0 = time.perf_counter()
    rows = evaluate(args)
    summary = summarise(rows)
    raw = {"environment": env, "args": vars(args), "summary": summary, "rows": rows,
           "seconds": time.perf_counter() - t0}
    path = common.write_result(args.name, markdown(rows, summary, env), raw)
    print(f"wrote {path.relative_to(common.REPO)}")
    print(summary)


if __name__ == "__main__":
    main()
