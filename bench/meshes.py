"""The test meshes as ground truth: where a face normal is not "outward" because the mesh
passes through itself.

`bench/accuracy.py` scores a normal as outward when it agrees in sign with the face normal of
the mesh at its sample. That is the outward side of the solid only where the mesh bounds a
solid once. Where one part of a mesh passes into another (cow's tail into its rump, teapot's
spout and handle into the pot), the samples on the buried part lie inside the solid: the
mesh's winding number is 1 on the side their face normal points to as well as on the other
(2 there), and no orientation of such points is "outward". This script measures, per mesh,
the share of the accuracy bench's clean samples that lie on such buried surfaces (the exact
winding number of the mesh, a sum of the triangles' solid angles, 1e-4 of the diagonal along
the face normal is above 1/2), and how many of dipole-rs's wrong signs lie there.

    python bench/meshes.py            # 15 meshes, the clean 10k-point clouds of accuracy.py
    python bench/meshes.py --n 15000  # the clouds of bench/reconstruct.py's clean condition
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the working tree's python/ first on sys.path)
from common import fmt  # noqa: E402

import dipole_rs  # noqa: E402

#: Offset along the face normal at which the winding number is taken, in diagonals.
OFFSET = 1e-4
#: Queries x triangles per block of the solid-angle sum (bounds memory at about 300 MB).
BLOCK = 4_000_000


def winding_numbers(vertices, faces, queries):
    """(m,) float64 exact generalised winding numbers of the triangle mesh at `queries`: the sum
    of the triangles' signed solid angles over 4 pi (Van Oosterom and Strackee's formula)."""
    triangles = np.asarray(vertices, np.float64)[np.asarray(faces)]
    out = np.empty(len(queries))
    step = max(1, BLOCK // len(triangles))
    for start in range(0, len(queries), step):
        q = queries[start:start + step, None, None, :]
        a, b, c = (triangles[None, :, i, :] - q[:, :, 0, :] for i in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("qfi,qfi->qf", a, np.cross(b, c))
        dots = (np.einsum("qfi,qfi->qf", a, b) * lc + np.einsum("qfi,qfi->qf", b, c) * la
                + np.einsum("qfi,qfi->qf", c, a) * lb)
        out[start:start + step] = np.arctan2(det, la * lb * lc + dots).sum(axis=1) / (2 * np.pi)
    return out


def buried(mesh, points, true_normals):
    """(n,) bool: samples whose face normal points into the solid (the winding number there is
    above 1/2)."""
    diagonal = float(np.linalg.norm(np.ptp(np.asarray(mesh.vertices), axis=0)))
    return winding_numbers(mesh.vertices, mesh.faces, points + OFFSET * diagonal * true_normals) > 0.5


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10_000, help="points per cloud (default 10000, as accuracy.py)")
    ap.add_argument("--seed", type=int, default=0, help="base seed (default 0, as accuracy.py)")
    ap.add_argument("--meshes", help="comma-separated mesh stems (default: all)")
    args = ap.parse_args(argv)
    names = args.meshes.split(",") if args.meshes else common.mesh_names()
    env = common.environment()
    rows, raw = [], []
    for name in names:
        mesh = common.load_mesh(name)
        seed = common.stable_seed(name, "clean", args.n, base=args.seed)
        points, truth = common.cloud(mesh, args.n, 0.0, 1.0, seed)
        inside = buried(mesh, points, truth)
        normals = dipole_rs.orient(points)
        wrong = np.einsum("ij,ij->i", normals, truth) < 0
        free = ~inside
        entry = {"mesh": name, "held_out": name in common.HELD_OUT, "faces": len(mesh.faces),
                 "closed": bool(mesh.is_watertight), "buried": int(inside.sum()), "wrong": int(wrong.sum()),
                 "wrong_buried": int((wrong & inside).sum()), "outward": float(1 - wrong.mean()),
                 "outward_elsewhere": float(1 - wrong[free].mean()) if free.any() else None}
        raw.append(entry)
        rows.append([name + (" †" if entry["held_out"] else ""), entry["faces"], "yes" if entry["closed"] else "no",
                     f"{entry['buried']} ({fmt(inside.mean(), 4)})", entry["wrong"], entry["wrong_buried"],
                     fmt(entry["outward"], 4), fmt(entry["outward_elsewhere"], 4)])
        print(" | ".join(map(str, rows[-1])), flush=True)
    headers = ["mesh", "faces", "closed", "samples on buried surfaces (share)", "dipole-rs wrong", "of them buried",
               "outward", "outward off buried surfaces"]
    note = (f"Clean clouds of {args.n} points (bench/accuracy.py's draw, base seed {args.seed}), dipole-rs defaults. "
            f"Buried: the mesh's exact winding number {OFFSET:g} diagonals along the sample's face normal is above "
            "1/2, i.e. the face normal points into the solid (the sample lies on a part of the mesh inside another "
            "part). † held-out mesh. " + common.environment_line(env))
    markdown = common.md_table(headers, rows) + "\n\n" + note
    common.write_result("meshes" if args.n == 10_000 else f"meshes-{args.n}", markdown, {"rows": raw, "environment": env})
    print(markdown)


if __name__ == "__main__":
    main()
