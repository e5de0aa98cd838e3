"""Raw captures as files hold them: exact copies, junk points far away, coarse quantisation.

Each cloud is a ground surface, so the truth is the aerial rule of data/real/README.md: points
whose reference normal (PCA of 30 neighbours) is within 45 degrees of vertical face up (+z).

* autzen.las (data/real), as is and with two junk records: at the file's origin (0, 0, 0; a
  million feet off) and 10 tile widths away (what `artefacts.far_apart` orients on its own);
* plane.laz (data/real, laspy's test data): a dense patch stored at its LAS scale of 1 cm, 60%
  of its records exact copies of another (`artefacts.distinct_rows` orients them once);
* a simulated ground patch quantised to 0.64 and 0.96 point spacings, with noise of 0.13
  spacings (`artefacts.dequantised` dithers it for the stages).

A second table takes closed meshes (spot, cow, fandisk; 10k points) with points scattered
uniformly in their boxes (10% and 20% as many), scored outward on the surface's points
against the mesh's face normals (the final winding check, `refine.surface_level`, turns back a
surface the stages flipped).

A third table reconstructs objects far apart in one cloud: a cow (10k points, its face normals)
alone, with a copy 30 or 300 of its sizes away and with a ball of 1% of its points 30 sizes away, `dipole_rs.reconstruct` (each piece in an
octree of its own, `reconstruct.separate_pieces`) against Open3D's screened Poisson
(`create_from_point_cloud_poisson`, the same depth, the same normals) in the same run; Chamfer
distance to the true meshes, in thousandths of one cow's diagonal.

dipole-rs is run without a hint (`orient(points)`: the geometry implies up) and with the up hint
the CLI gives LAS files; Open3D's PCA normals + MST (`orient_normals_consistent_tangent_plane`,
k = 20) are scored sign-free (it cannot know up), in the same run, and the time ratio reported.

    python bench/raw_captures.py               # about a minute
    python bench/raw_captures.py --skip-open3d
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the working tree's python/ first on sys.path)
from common import REPO, fmt, fmt_seconds, md_table  # noqa: E402

import dipole_rs  # noqa: E402
from dipole_rs import _core  # noqa: E402
from dipole_rs.io import read_point_cloud  # noqa: E402

#: A judged point's reference normal is within this many degrees of vertical.
JUDGED_DEGREES = 45.0
#: The second table: closed meshes and the shares of scattered points added to them.
SCATTERED_MESHES = ("spot", "cow", "fandisk")
SCATTERED_SHARES = (0.1, 0.2)
#: The third table: how far apart (in the mesh's diagonals) the copy of the mesh lies.
APART_MESH, APART_DISTANCES = "cow", (None, 30.0, 300.0)
#: ... and a small ball (this share of the mesh's points, a tenth of its size) this far away.
APART_BALL_SHARE, APART_BALL_DISTANCE = 0.01, 30.0


def apart_rows(skip_open3d):
    """The third table: a mesh alone and with a copy far away, reconstructed by dipole-rs and
    by Open3D's Poisson (the face normals for both)."""
    import trimesh
    from reconstruct import TrueSurface

    mesh = common.load_mesh(APART_MESH)
    points, normals = common.cloud(mesh, 10_000, 0.0, 1.0, common.stable_seed(APART_MESH, "apart", 10_000))
    diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    rows, raw = [], []
    for apart in (*APART_DISTANCES, "ball"):
        if apart is None:
            cloud, cloud_normals, truth_mesh = points, normals, mesh
        elif apart == "ball":
            ball = trimesh.creation.icosphere(4, radius=0.05 * diagonal)
            ball.apply_translation([APART_BALL_DISTANCE * diagonal, 0.0, 0.0])
            ball_points, ball_normals = common.cloud(ball, int(APART_BALL_SHARE * len(points)), 0.0, 1.0,
                                                     common.stable_seed(APART_MESH, "apart-ball"))
            cloud, cloud_normals = np.vstack([points, ball_points]), np.vstack([normals, ball_normals])
            truth_mesh = trimesh.util.concatenate([mesh, ball])
        else:
            shift = np.array([apart * diagonal, 0.0, 0.0])
            cloud, cloud_normals = np.vstack([points, points + shift]), np.vstack([normals, normals])
            truth_mesh = trimesh.util.concatenate([mesh, mesh.copy().apply_translation(shift)])
        truth = TrueSurface(truth_mesh, common.stable_seed(APART_MESH, "apart-truth"))
        scale = truth.diagonal / diagonal * 1e3  # thousandths of one mesh's diagonal
        ours, seconds = common.timed(dipole_rs.reconstruct, cloud, cloud_normals)
        entry = {"apart": apart, "points": len(cloud), "pieces": ours.metadata["poisson_pieces"],
                 "depth": ours.metadata["poisson_depth"], "chamfer": truth.chamfer(ours, 0)[0] * scale, "seconds": seconds}
        if not skip_open3d:
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
            pcd.normals = o3d.utility.Vector3dVector(cloud_normals)
            (theirs, _), o3d_seconds = common.timed(o3d.geometry.TriangleMesh.create_from_point_cloud_poisson, pcd,
                                                    depth=int(entry["depth"]))
            theirs = trimesh.Trimesh(np.asarray(theirs.vertices), np.asarray(theirs.triangles), process=False)
            entry.update(open3d=truth.chamfer(theirs, 0)[0] * scale, open3d_seconds=o3d_seconds)
        raw.append(entry)
        label = ("alone" if apart is None else f"a ball of {APART_BALL_SHARE:.0%} of its points {APART_BALL_DISTANCE:g} "
                 "sizes away" if apart == "ball" else f"a copy {apart:g} sizes away")
        rows.append([label, f"{len(cloud):,}", entry["pieces"],
                     fmt(entry["chamfer"], 3), fmt_seconds(seconds),
                     "—" if skip_open3d else fmt(entry["open3d"], 3), "—" if skip_open3d else fmt_seconds(o3d_seconds)])
        print(" | ".join(map(str, rows[-1])), flush=True)
    return rows, raw


def ground_patch(step_spacings, noise_spacings, n=18_000, seed=0):
    """A gently curved 2.2 m x 2 m ground patch of `n` points (1.56 cm spacing) with Gaussian
    noise, quantised to the given step and shifted to UTM-like coordinates."""
    spacing = float(np.sqrt(2.2 * 2.0 / n))
    rng = np.random.default_rng(seed)
    xy = rng.random((n, 2)) * [2.2, 2.0]
    z = 0.02 * np.sin(2 * xy[:, 0]) + noise_spacings * spacing * rng.standard_normal(n)
    step = step_spacings * spacing
    return np.round(np.c_[xy, z] / step) * step + [1.4e6, 4.2e6, 68.0]


def clouds():
    """``[(name, points, judged rows)]``: the judged rows are the original points (junk records
    are never judged)."""
    autzen = read_point_cloud(REPO / "data" / "real" / "autzen.las").points
    side = float(np.ptp(autzen, axis=0).max())
    far = autzen.min(axis=0) - 10 * side * np.array([[1.0, 1.0, 0.0], [1.0, 0.99, 0.0]])
    out = [
        ("autzen.las", autzen, len(autzen)),
        ("autzen.las + 2 junk points at (0, 0, 0)", np.vstack([autzen, np.zeros((2, 3))]), len(autzen)),
        ("autzen.las + 2 junk points 10 tile widths away", np.vstack([autzen, far]), len(autzen)),
    ]
    plane = read_point_cloud(REPO / "data" / "real" / "plane.laz").points
    out.append(("plane.laz (1 cm scale, 60% copies)", plane, len(plane)))
    for step in (0.64, 0.96):
        patch = ground_patch(step, 0.13)
        out.append((f"ground patch quantised to {step:g} spacings, noise 0.13", patch, len(patch)))
    return out


def judged_rows(points):
    """(n,) bool: the reference normal (PCA of 30 neighbours) within `JUDGED_DEGREES` of vertical."""
    reference = _core.estimate_normals(np.ascontiguousarray(points), 30, "pca")
    return np.abs(reference[:, 2]) > np.cos(np.radians(JUDGED_DEGREES))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skip-open3d", action="store_true", help="leave Open3D's MST out")
    args = ap.parse_args(argv)
    env = common.environment()
    rows, raw = [], []
    every = clouds()
    dipole_rs.orient(every[0][1][:5000])  # warm-up: the network's sessions load once per process
    for name, points, n_judged in every:
        judged = np.zeros(len(points), dtype=bool)
        judged[:n_judged] = judged_rows(points[:n_judged])
        result, seconds = common.timed(dipole_rs.orient_detailed, points)
        hinted, hinted_seconds = common.timed(dipole_rs.orient, points, up=(0, 0, 1))
        entry = {"cloud": name, "points": len(points), "judged": int(judged.sum()),
                 "no_hint": float(np.mean(result.normals[judged, 2] > 0)), "no_hint_seconds": seconds,
                 "up_hint": float(np.mean(hinted[judged, 2] > 0)), "up_hint_seconds": hinted_seconds,
                 "duplicate_points": result.stats["duplicate_points"], "far_points": result.stats["far_points"],
                 "implied_hint": result.stats.get("implied_hint")}
        if not args.skip_open3d:
            try:
                normals, o3d_seconds = common.timed(common.open3d_orient, points)
                up = float(np.mean(normals[judged, 2] > 0))
                entry.update(open3d=max(up, 1 - up), open3d_seconds=o3d_seconds)
            except Exception as exc:  # Qhull refuses some flat clouds
                entry.update(open3d=None, open3d_error=f"{type(exc).__name__}: {exc}"[:120])
        raw.append(entry)
        o3d = entry.get("open3d")
        rows.append([name, f"{len(points):,}", f"{entry['judged']:,}", entry["duplicate_points"], entry["far_points"],
                     fmt(entry["no_hint"], 4), fmt_seconds(seconds), fmt(entry["up_hint"], 4), fmt_seconds(hinted_seconds),
                     "—" if args.skip_open3d else ("error" if o3d is None else fmt(o3d, 4)),
                     "—" if o3d is None else fmt_seconds(entry["open3d_seconds"]),
                     "—" if o3d is None else f"{seconds / entry['open3d_seconds']:.2f}×"])
        print(" | ".join(map(str, rows[-1])), flush=True)
    scattered_rows = []
    for name in SCATTERED_MESHES:
        points, truth = common.cloud(common.load_mesh(name), 10_000, 0.0, 1.0, common.stable_seed(name, "clean", 10_000))
        lo, hi = points.min(axis=0), points.max(axis=0)
        for share in SCATTERED_SHARES:
            extra = lo + (hi - lo) * np.random.default_rng(1).random((int(share * len(points)), 3))
            cloud = np.vstack([points, extra])
            result, seconds = common.timed(dipole_rs.orient_detailed, cloud)
            entry = {"mesh": name, "scattered_share": share, "outward": common.outward(result.normals[:len(points)], truth),
                     "seconds": seconds, "final_flip": result.stats["final_flip"]}
            if not args.skip_open3d:
                normals, o3d_seconds = common.timed(common.open3d_orient, cloud)
                entry.update(open3d=common.sign_free(common.outward(normals[:len(points)], truth)), open3d_seconds=o3d_seconds)
            raw.append(entry)
            scattered_rows.append([name, f"{share:.0%}", fmt(entry["outward"], 4), "yes" if entry["final_flip"] else "no",
                                   fmt_seconds(seconds), "—" if args.skip_open3d else fmt(entry["open3d"], 4),
                                   "—" if args.skip_open3d else fmt_seconds(entry["open3d_seconds"])])
            print(" | ".join(map(str, scattered_rows[-1])), flush=True)
    far_rows, far_raw = apart_rows(args.skip_open3d)
    raw += far_raw
    headers = ["cloud", "points", "judged", "copies", "far points", "dipole-rs no hint (up)", "time",
               "dipole-rs up hint", "time", "Open3D MST sign-free", "time", "dipole-rs (no hint) / Open3D time"]
    note = ("Share of the judged points facing up (reference normal, PCA of 30 neighbours, within "
            f"{JUDGED_DEGREES:g} degrees of vertical; junk records never judged). copies / far points: "
            "`Orientation.stats` `duplicate_points` / `far_points`. " + common.environment_line(env))
    scattered = md_table(["mesh (10k points)", "scattered points", "dipole-rs outward", "final winding flip", "time",
                          "Open3D MST sign-free", "time"], scattered_rows)
    table = (md_table(headers, rows) + "\n\n" + note + "\n\nClosed meshes with scattered points (outward share of "
             "the surface's points against the face normals; Open3D sign-free):\n\n" + scattered
             + f"\n\nObjects far apart, reconstructed ({APART_MESH}, 10k points, its face normals; Chamfer distance "
             "to the true meshes in thousandths of one mesh's diagonal; Open3D's Poisson at dipole-rs's depth, "
             "untrimmed):\n\n"
             + md_table(["cloud", "points", "pieces", "dipole-rs reconstruct", "time", "Open3D Poisson", "time"], far_rows))
    common.publish("raw-captures", "# Raw captures (`python bench/raw_captures.py`)\n\n" + table, table,
                   {"rows": raw, "environment": env})


if __name__ == "__main__":
    main()
