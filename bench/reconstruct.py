"""Surface reconstruction from oriented normals: how close the Poisson mesh comes to the truth.

For every mesh and condition a seeded cloud is sampled (as in `accuracy.py`: clean; 0.3% and
0.6% Gaussian noise of the bounding-box diagonal with a tenfold density change), and the same
reconstruction, `dipole_rs.reconstruct` (PyMeshLab's screened Poisson, default depth, screening
weight and density trim; on a noisy cloud the points are first moved onto jets over their neighbours,
weighted by how well their normals agree, `denoise_points`, whatever the normals), is run with these sets of
normals:

* (a) dipole-rs: `dipole_rs.orient` with its defaults (network on) but ``turn_normals=False``
  (signs only), reconstructed as `dipole_rs.reconstruct(points)` does it (``refit_normals=True``:
  the directions are refitted with jets over the neighbours whose normals agree: quadratic ones
  over 2.5 times the neighbours on a noisy cloud (the plane where an F test finds the curvature
  terms not significant), cubic ones over 1.25 times on a clean one,
  the signs kept). The CLI's ``--mesh`` reconstructs from the normals it writes, whose
  directions the winding-gradient stage turned where they lay far off the winding number's
  slope: with those, the mean ratio to (b) was 1.1155 instead of 1.1144 (2026-12-22),
* (a') dipole-rs's normals with every sign set by the truth (refitted as in (a)): what (a) would reach with a
  perfect orientation, so (a) - (a') is the orientation's share of the gap and (a') - (b) is
  the share of normal estimation (jets on noisy points against exact face normals),
* (b) the true normals (the mesh's face normals at the samples): the best any orientation
  can do with this reconstruction,
* (b~) the mesh's smooth normals: its vertex normals interpolated over the face at each
  sample's nearest surface point. The meshes are coarse (5.8k-12k faces for 15k points,
  adjacent faces 5-11 degrees apart on the organic ones), so the face normals carry facets that a
  smooth fit to the points cannot see; (a)/(b~) shows how much of (a)/(b) that is,
* (c) Open3D: PCA normals + Hoppe MST (`orient_normals_consistent_tangent_plane`), with the
  k that dipole-rs picks for the cloud (`auto_k`) for both, as in `accuracy.py`. The MST
  cannot tell inside from outside (its global sign is arbitrary), so Open3D's normals are
  reconstructed with both signs and the better mesh is kept.

Beside them, (a) and (b) are run once more as `reconstruct` did before: PoissonRecon's default
screening weight of 4 (now it is picked from the cloud's noise), the points as sampled (no
denoising) and, for (a), the normals as `orient` returns them (no refit), to show what the new
defaults change for each.

The score is the symmetric Chamfer distance between the reconstruction and the true mesh:
50k points sampled uniformly on each surface, the mean exact point-to-triangle distance to the
other surface in each direction (Open3D's raycasting scene), averaged, relative to the true
mesh's bounding-box diagonal.

    python bench/reconstruct.py              # 8 meshes x 3 conditions, 15k points
    python bench/reconstruct.py --quick      # 3 meshes x 2 conditions, 5k points
    python bench/reconstruct.py --conditions noisy-0.15 --name reconstruct-low-noise
                                             # 8 meshes at 0.15% noise (not in the targets)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the working tree's python/ first on sys.path)
from common import fmt, fmt_seconds  # noqa: E402

import dipole_rs  # noqa: E402  (the working tree's, after common)

MESHES = ("bumpy-cube", "cow", "fandisk", "homer", "spot", "cheburashka", "face", "lilium")
QUICK_MESHES = ("cow", "face", "fandisk")
CONDITIONS = ("clean", "noisy-0.3", "noisy-0.6")
QUICK_CONDITIONS = ("clean", "noisy-0.6")
#: Conditions run only when asked for (``--conditions``), outside the default set and its
#: targets: ``name -> (noise, density ratio)``. 0.15% noise measures 0.18-0.22 spacings, where
#: `dipole_rs.auto_k` has not grown yet and `reconstruct.NOISY_NOISE` decides.
EXTRA_CONDITIONS = {"noisy-0.15": (0.0015, 10.0)}
ALL_CONDITIONS = {**common.CONDITIONS, **EXTRA_CONDITIONS}
CHAMFER_SAMPLES = 50_000
TARGET_RATIO = 1.10
#: The screening weight of the "old settings" columns (PoissonRecon's default).
FIXED_POINT_WEIGHT = 4.0


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", help=f"comma-separated mesh stems (default: {','.join(MESHES)})")
    ap.add_argument("--conditions", help=f"comma-separated, from {','.join(ALL_CONDITIONS)} "
                                         f"(default: {','.join(CONDITIONS)})")
    ap.add_argument("--n", type=int, default=15_000, help="points per cloud (default 15000)")
    ap.add_argument("--threads", type=int, default=1,
                    help="PoissonRecon threads (default 1: steadier times on a shared machine)")
    ap.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    ap.add_argument("--quick", action="store_true",
                    help=f"meshes {','.join(QUICK_MESHES)}, conditions {','.join(QUICK_CONDITIONS)}, 5000 points; "
                         "writes reconstruct-quick.md, not the README")
    ap.add_argument("--name", help="result file stem (default reconstruct, or reconstruct-quick with --quick)")
    args = ap.parse_args(argv)
    if args.quick:
        args.meshes = args.meshes or ",".join(QUICK_MESHES)
        args.conditions = args.conditions or ",".join(QUICK_CONDITIONS)
        if args.n == 15_000:
            args.n = 5_000
    args.meshes = args.meshes.split(",") if args.meshes else list(MESHES)
    args.conditions = args.conditions.split(",") if args.conditions else list(CONDITIONS)
    bad = [c for c in args.conditions if c not in ALL_CONDITIONS]
    if bad:
        ap.error(f"unknown conditions {bad}; choose from {list(ALL_CONDITIONS)}")
    args.name = args.name or ("reconstruct-quick" if args.quick else "reconstruct")
    return args


def _scene(vertices, faces):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    return scene


def _distances(scene, queries):
    import open3d as o3d

    return scene.compute_distance(o3d.core.Tensor(np.asarray(queries, dtype=np.float32))).numpy().astype(np.float64)


def _surface_samples(mesh, count, seed):
    import trimesh

    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    return samples


class TrueSurface:
    """The true mesh, its diagonal, its raycasting scene and its surface samples (built once)."""

    def __init__(self, mesh, seed):
        self.mesh = mesh
        self.diagonal = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
        self.scene = _scene(mesh.vertices, mesh.faces)
        self.samples = _surface_samples(mesh, CHAMFER_SAMPLES, seed)

    def smooth_normals(self, points, face_normals):
        """(n, 3) the mesh's vertex normals interpolated (barycentric) at the nearest surface
        point of each of `points`, on the side of `face_normals`."""
        import open3d as o3d

        nearest = self.scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
        faces = np.asarray(self.mesh.faces)[nearest["primitive_ids"].numpy().astype(np.int64)]
        uv = nearest["primitive_uvs"].numpy().astype(np.float64)
        weights = np.c_[1.0 - uv.sum(axis=1), uv]
        normals = np.einsum("ik,ikj->ij", weights, np.asarray(self.mesh.vertex_normals)[faces])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return normals * np.where(np.einsum("ij,ij->i", normals, face_normals) < 0, -1.0, 1.0)[:, None]

    def chamfer(self, reconstruction, seed):
        """``(symmetric, reconstruction -> truth, truth -> reconstruction)``, each a mean
        distance relative to the true bounding-box diagonal."""
        to_truth = _distances(self.scene, _surface_samples(reconstruction, CHAMFER_SAMPLES, seed)).mean()
        to_reconstruction = _distances(_scene(reconstruction.vertices, reconstruction.faces), self.samples).mean()
        return ((to_truth + to_reconstruction) / 2 / self.diagonal, to_truth / self.diagonal,
                to_reconstruction / self.diagonal)


def run_case(points, normals, truth, seed, threads=1, **options):
    t0 = time.perf_counter()
    try:
        mesh = dipole_rs.reconstruct(points, normals, threads=threads, **options)
    except Exception as exc:  # noqa: BLE001 - a failure is a result
        return {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"}
    seconds = time.perf_counter() - t0
    chamfer, to_truth, to_reconstruction = truth.chamfer(mesh, seed)
    return {"chamfer": chamfer, "to_truth": to_truth, "to_reconstruction": to_reconstruction,
            "poisson_seconds": seconds, "faces": int(len(mesh.faces)), "depth": int(mesh.metadata["poisson_depth"]),
            "point_weight": float(mesh.metadata["poisson_point_weight"]), "refit_k": mesh.metadata["refit_k"],
            "refit_degree": mesh.metadata["refit_degree"], "denoise_k": mesh.metadata["denoise_k"],
            "watertight": bool(mesh.is_watertight)}


def open3d_interop_check(n=5000, seed=0):
    """`dipole_rs.orient_open3d` on a real ``open3d.geometry.PointCloud`` (the unit tests use a
    stand-in, since Open3D cannot be imported on a fresh machine): the normals it stores must be
    exactly `orient`'s, in place."""
    import open3d as o3d

    points, truth = common.cloud(common.load_mesh("spot"), n, 0.0, 1.0, seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    returned = dipole_rs.orient_open3d(pcd)
    stored = np.asarray(pcd.normals)
    expected = dipole_rs.orient(points)
    result = {"points": n, "in_place": returned is pcd, "has_normals": bool(pcd.has_normals()),
              "max_abs_difference_to_orient": float(np.abs(stored - expected).max()),
              "outward": common.outward(stored, truth)}
    result["ok"] = result["in_place"] and result["has_normals"] and result["max_abs_difference_to_orient"] < 1e-6
    return result


def evaluate(args):
    rows = []
    for name in args.meshes:
        mesh = common.load_mesh(name)
        truth = TrueSurface(mesh, common.stable_seed(name, "truth-samples", base=args.seed))
        for cond in args.conditions:
            noise, density = ALL_CONDITIONS[cond]
            seed = common.stable_seed(name, cond, args.n, base=args.seed)
            points, true_normals = common.cloud(mesh, args.n, noise, density, seed)
            k = dipole_rs.auto_k(points)
            row = {"name": name, "condition": cond, "n": len(points), "k": k, "closed": bool(mesh.is_watertight),
                   "held_out": name in common.HELD_OUT}
            chamfer_seed = common.stable_seed(name, cond, "chamfer", base=args.seed)

            oriented, seconds = common.timed(dipole_rs.orient, points, turn_normals=False)
            row["dipole"] = run_case(points, oriented, truth, chamfer_seed, args.threads, refit_normals=True)
            row["dipole"]["orient_seconds"] = seconds
            row["dipole"]["outward"] = common.outward(oriented, true_normals)
            signs = np.where(np.einsum("ij,ij->i", oriented, true_normals) < 0, -1.0, 1.0)
            row["dipole_signs_fixed"] = run_case(points, oriented * signs[:, None], truth, chamfer_seed, args.threads,
                                                 refit_normals=True)
            row["truth"] = run_case(points, true_normals, truth, chamfer_seed, args.threads)
            row["truth_smooth"] = run_case(points, truth.smooth_normals(points, true_normals), truth, chamfer_seed,
                                           args.threads)
            row["dipole_fixed_weight"] = run_case(points, oriented, truth, chamfer_seed, args.threads,
                                                  point_weight=FIXED_POINT_WEIGHT, denoise=False)
            row["truth_fixed_weight"] = run_case(points, true_normals, truth, chamfer_seed, args.threads,
                                                 point_weight=FIXED_POINT_WEIGHT, denoise=False)

            try:
                open3d_normals, seconds = common.timed(common.open3d_orient, points, k=k, knn=k)
            except Exception as exc:  # noqa: BLE001 - a failure is a result (Qhull refuses flat clouds)
                row["open3d"] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"}
            else:
                plus = run_case(points, open3d_normals, truth, chamfer_seed, args.threads)
                minus = run_case(points, -open3d_normals, truth, chamfer_seed, args.threads)
                candidates = [(r, s) for r, s in ((plus, 1), (minus, -1)) if "chamfer" in r]
                if candidates:
                    best, sign = min(candidates, key=lambda t: t[0]["chamfer"])
                    best = dict(best, sign=sign, other_sign_chamfer=(minus if sign == 1 else plus).get("chamfer"))
                else:
                    best = plus
                best["orient_seconds"] = seconds
                best["outward"] = common.outward(open3d_normals * best.get("sign", 1), true_normals)
                row["open3d"] = best
            if "chamfer" in row["dipole"] and "chamfer" in row["truth"]:
                row["ratio_truth"] = row["dipole"]["chamfer"] / row["truth"]["chamfer"]
            if "chamfer" in row["dipole"] and "chamfer" in row["truth_smooth"]:
                row["ratio_smooth_truth"] = row["dipole"]["chamfer"] / row["truth_smooth"]["chamfer"]
            if "chamfer" in row["dipole_signs_fixed"] and "chamfer" in row["truth"]:
                row["ratio_signs_fixed_truth"] = row["dipole_signs_fixed"]["chamfer"] / row["truth"]["chamfer"]
            if "chamfer" in row["dipole"] and "chamfer" in row["open3d"]:
                row["ratio_open3d"] = row["dipole"]["chamfer"] / row["open3d"]["chamfer"]
            if "chamfer" in row["dipole_fixed_weight"] and "chamfer" in row["truth_fixed_weight"]:
                row["ratio_truth_fixed_weight"] = (row["dipole_fixed_weight"]["chamfer"]
                                                   / row["truth_fixed_weight"]["chamfer"])
            rows.append(row)
            print(_progress_line(row), flush=True)
    return rows


def _c(result):
    return fmt(result["chamfer"] * 1e3, 3) if "chamfer" in result else result.get("error", "—")


def _progress_line(row):
    return (f"{row['name']:>12s} {row['condition']:<10s} k={row['k']:<3d} dipole {_c(row['dipole'])} "
            f"signs-fixed {_c(row['dipole_signs_fixed'])} truth {_c(row['truth'])} smooth truth {_c(row['truth_smooth'])} open3d {_c(row['open3d'])} (x1e-3 of the diagonal) "
            f"ratio {fmt(row.get('ratio_truth'), 3)} (weight {fmt(row['dipole'].get('point_weight'), 2)}); "
            f"weight {FIXED_POINT_WEIGHT:g}: dipole {_c(row['dipole_fixed_weight'])} truth {_c(row['truth_fixed_weight'])} "
            f"ratio {fmt(row.get('ratio_truth_fixed_weight'), 3)}")


def summarise(rows):
    ratios = [r["ratio_truth"] for r in rows if "ratio_truth" in r]
    fixed_ratios = [r["ratio_signs_fixed_truth"] for r in rows if "ratio_signs_fixed_truth" in r]
    smooth_ratios = [r["ratio_smooth_truth"] for r in rows if "ratio_smooth_truth" in r]
    fixed_weight_ratios = [r["ratio_truth_fixed_weight"] for r in rows if "ratio_truth_fixed_weight" in r]
    dipole_chamfers = [r["dipole"]["chamfer"] for r in rows if "chamfer" in r["dipole"]]
    dipole_fixed_weight_chamfers = [r["dipole_fixed_weight"]["chamfer"] for r in rows
                                    if "chamfer" in r["dipole_fixed_weight"]]
    noisy = [r for r in rows if r["condition"] != "clean"]
    # Open3D's failure (its MST's Qhull refuses some flat clouds) where dipole-rs has a surface counts as better.
    noisy_better = [r for r in noisy if r.get("ratio_open3d", np.inf) < 1
                    or ("chamfer" in r["dipole"] and "error" in r["open3d"])]
    by_condition = {}
    for cond in dict.fromkeys(r["condition"] for r in rows):
        sub = [r for r in rows if r["condition"] == cond and "ratio_truth" in r]
        if sub:
            by_condition[cond] = {
                "dipole": float(np.mean([r["dipole"]["chamfer"] for r in sub])),
                "truth": float(np.mean([r["truth"]["chamfer"] for r in sub])),
                "truth_smooth": float(np.mean([r["truth_smooth"]["chamfer"] for r in sub if "chamfer" in r["truth_smooth"]])),
                "ratio_smooth_truth": float(np.mean([r["ratio_smooth_truth"] for r in sub if "ratio_smooth_truth" in r])),
                "signs_fixed": float(np.mean([r["dipole_signs_fixed"]["chamfer"] for r in sub
                                              if "chamfer" in r["dipole_signs_fixed"]])),
                "open3d": float(np.mean([r["open3d"]["chamfer"] for r in sub if "chamfer" in r["open3d"]])),
                "ratio_truth": float(np.mean([r["ratio_truth"] for r in sub])),
                "dipole_fixed_weight": float(np.mean([r["dipole_fixed_weight"]["chamfer"] for r in sub
                                                      if "chamfer" in r["dipole_fixed_weight"]])),
                "truth_fixed_weight": float(np.mean([r["truth_fixed_weight"]["chamfer"] for r in sub
                                                     if "chamfer" in r["truth_fixed_weight"]])),
                "ratio_truth_fixed_weight": float(np.mean([r["ratio_truth_fixed_weight"] for r in sub
                                                           if "ratio_truth_fixed_weight" in r])),
            }
    return {
        "mean_ratio_truth": float(np.mean(ratios)) if ratios else None,
        "max_ratio_truth": float(np.max(ratios)) if ratios else None,
        "mean_ratio_signs_fixed_truth": float(np.mean(fixed_ratios)) if fixed_ratios else None,
        "mean_ratio_smooth_truth": float(np.mean(smooth_ratios)) if smooth_ratios else None,
        "mean_ratio_truth_fixed_weight": float(np.mean(fixed_weight_ratios)) if fixed_weight_ratios else None,
        "mean_dipole_chamfer": float(np.mean(dipole_chamfers)) if dipole_chamfers else None,
        "mean_dipole_chamfer_fixed_weight": (float(np.mean(dipole_fixed_weight_chamfers))
                                             if dipole_fixed_weight_chamfers else None),
        "clouds": len(rows),
        "noisy_clouds": len(noisy),
        "noisy_better_than_open3d": len(noisy_better),
        "noisy_not_better": [f"{r['name']} {r['condition']}" for r in noisy if r not in noisy_better],
        "target_ratio_met": bool(ratios) and float(np.mean(ratios)) <= TARGET_RATIO,
        "target_open3d_met": len(noisy) > 0 and len(noisy_better) == len(noisy),
        "by_condition": by_condition,
    }


COND_HEADERS = ["", "(a) dipole-rs", "(a') signs fixed", "(b) truth", "(b~) smooth truth", "(c) Open3D", "(a)/(b)",
                "(a)/(b~)",
                f"(a) weight {FIXED_POINT_WEIGHT:g}", f"(b) weight {FIXED_POINT_WEIGHT:g}",
                f"(a)/(b) weight {FIXED_POINT_WEIGHT:g}"]


def _milli(x):
    return None if x is None else x * 1e3


def markdown(rows, summary, args, env):
    headers = ["mesh", "condition", "k", "(a) dipole-rs normals", "(a') signs fixed", "(b) true normals",
               "(b~) smooth true normals", "(c) Open3D normals + MST", "(a)/(b)", "(a)/(b~)", "(a)/(c)", "screening weight", f"(a) weight {FIXED_POINT_WEIGHT:g}",
               f"(b) weight {FIXED_POINT_WEIGHT:g}", "dipole-rs outward", "Poisson time (a)"]
    table = []
    for r in rows:
        name = r["name"] + (" †" if r["held_out"] else "") + ("" if r["closed"] else " (open)")
        table.append([name, r["condition"], r["k"], _c(r["dipole"]), _c(r["dipole_signs_fixed"]), _c(r["truth"]),
                      _c(r["truth_smooth"]), _c(r["open3d"]),
                      fmt(r.get("ratio_truth"), 3), fmt(r.get("ratio_smooth_truth"), 3), fmt(r.get("ratio_open3d"), 3),
                      fmt(r["dipole"].get("point_weight"), 2), _c(r["dipole_fixed_weight"]), _c(r["truth_fixed_weight"]),
                      fmt(r["dipole"].get("outward"), 4), fmt_seconds(r["dipole"].get("poisson_seconds"))])
    cond_table = []
    for cond, s in summary["by_condition"].items():
        cond_table.append([f"**mean {cond}**", fmt(s["dipole"] * 1e3, 3), fmt(s["signs_fixed"] * 1e3, 3),
                           fmt(s["truth"] * 1e3, 3), fmt(s["truth_smooth"] * 1e3, 3),
                           fmt(s["open3d"] * 1e3, 3), fmt(s["ratio_truth"], 3), fmt(s["ratio_smooth_truth"], 3),
                           fmt(s["dipole_fixed_weight"] * 1e3, 3), fmt(s["truth_fixed_weight"] * 1e3, 3),
                           fmt(s["ratio_truth_fixed_weight"], 3)])
    # Four decimals: the mean lies within a thousandth of the target.
    ratio_line = (f"Mean (a)/(b) over the {summary['clouds']} clouds: **{fmt(summary['mean_ratio_truth'], 4)}** "
                  f"(target at most {TARGET_RATIO:.2f}: {'met' if summary['target_ratio_met'] else 'missed'}; "
                  f"worst cloud {fmt(summary['max_ratio_truth'], 3)}); with dipole-rs's normals but every sign "
                  f"set from the truth (a') it is {fmt(summary['mean_ratio_signs_fixed_truth'], 3)}: that much of the "
                  "gap is normal estimation (smooth jets on noisy points against exact face normals), not "
                  "orientation. Against the meshes' smooth normals (b~), their vertex normals interpolated over "
                  f"each face, (a)/(b~) is {fmt(summary['mean_ratio_smooth_truth'], 3)}: the face normals of (b) "
                  "carry the facets of these coarse meshes, which no smooth fit to the points sees. dipole-rs beats Open3D's pipeline on "
                  f"**{summary['noisy_better_than_open3d']} of {summary['noisy_clouds']}** noisy clouds (target: all; "
                  f"{'met' if summary['target_open3d_met'] else 'missed: ' + ', '.join(summary['noisy_not_better'])}). "
                  f"The screening weight chosen from the noise (`default_point_weight`), the refit of "
                  f"the normals over agreeing neighbours (`refit_directions`) and the denoising of noisy clouds' "
                  f"points (`denoise_points`) brought (a)'s mean Chamfer distance from "
                  f"{fmt(_milli(summary['mean_dipole_chamfer_fixed_weight']), 3)} (the previous defaults: weight "
                  f"{FIXED_POINT_WEIGHT:g}, no refit, no denoising) to {fmt(_milli(summary['mean_dipole_chamfer']), 3)}; with the "
                  f"previous defaults (a)/(b) is {fmt(summary['mean_ratio_truth_fixed_weight'], 3)} (true normals gain "
                  "more from less screening on noisy clouds than estimated ones).")
    notes = (f"{args.n} points per cloud, seeded (base seed {args.seed}); conditions as in `bench/accuracy.py` "
             "(clean; noisy-0.3 / noisy-0.6: Gaussian noise of 0.3% / 0.6% of the diagonal and a tenfold density "
             "change; noisy-0.15, run only when asked for: 0.15%, the same density change). The same reconstruction for every column: `dipole_rs.reconstruct` (PyMeshLab screened "
             "Poisson, depth from the point count, on a noisy cloud the points first moved onto quadratic jets "
             "over the 2.5x `auto_k` neighbours, each weighted by how far its normal (the one Poisson gets) turns "
             "from the point's, `exp(-(angle / 25 degrees)^2)`, none from the far side; "
             "screening weight from the noise left in the points, density trim 1.25 levels below the median); "
             "the weight-4 columns are the previous defaults (screening weight 4, the points as sampled, "
             "no refit). Chamfer distance: "
             f"{CHAMFER_SAMPLES // 1000}k uniform samples on each surface, mean exact distance to the other surface "
             "both ways, averaged, in thousandths of the true mesh's bounding-box diagonal (lower is better). "
             "(a) `dipole_rs.orient` defaults (network on) with `turn_normals=False` (signs only), reconstructed "
             "with `refit_normals=True` (as `reconstruct(points)` does: the directions refitted with jets over the neighbours whose "
             "normals are within 32 degrees: quadratic jets over 2.5x `auto_k` of them on a noisy cloud (the plane "
             "where an F test finds their curvature terms not significant), cubic "
             "ones over 1.25x on a clean one, the signs kept); (a') the same normals, each sign set to agree with the "
             "true normal; (b) the mesh's face normals at the samples; (b~) its vertex normals (trimesh's, "
             "from the faces around each vertex) interpolated at each sample's nearest surface point, on the side "
             "of the face normal; (c) Open3D "
             "PCA normals + `orient_normals_consistent_tangent_plane`, both with the k dipole-rs picks (`auto_k`): "
             "the MST's global sign is arbitrary, so both signs were reconstructed and the better mesh is shown. "
             "† held-out mesh (never used in training); (open): the true mesh is not closed.")
    lines = [ratio_line, "", common.md_table(COND_HEADERS, cond_table),
             "", notes]
    readme = "\n".join(lines) + "\nPer cloud: `bench/results/reconstruct.md`."
    full = "\n".join([f"# Surface reconstruction (`python bench/{Path(__file__).name}`)", "",
                      common.environment_line(env), "", ratio_line, "",
                      common.md_table(COND_HEADERS, cond_table), "",
                      common.md_table(headers, table, ["l", "l"] + ["r"] * (len(headers) - 2)), "", notes])
    return full, readme


def main(argv=None):
    args = parse_args(argv)
    env = common.environment()
    print(common.environment_line(env))
    t0 = time.perf_counter()
    interop = open3d_interop_check()
    print(f"orient_open3d on a real open3d.geometry.PointCloud: {interop}", flush=True)
    rows = evaluate(args)
    summary = summarise(rows)
    full, readme = markdown(rows, summary, args, env)
    full += (f"\n\n`dipole_rs.orient_open3d` on a real `open3d.geometry.PointCloud` ({interop['points']} points of spot): "
             f"{'in place, ' if interop['in_place'] else 'NOT in place, '}largest difference to `orient` "
             f"{interop['max_abs_difference_to_orient']:.1e}, outward {interop['outward']:.4f}: "
             f"{'ok' if interop['ok'] else 'FAILED'}.")
    raw = {"environment": env, "args": vars(args), "summary": summary, "open3d_interop": interop, "rows": rows,
           "seconds": time.perf_counter() - t0}
    if args.quick or args.name != "reconstruct":
        path = common.write_result(args.name, full, raw)
        print(f"wrote {path.relative_to(common.REPO)}")
    else:
        common.publish(args.name, full, readme, raw)
    print(summary)


if __name__ == "__main__":
    main()
