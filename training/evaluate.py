"""Evaluate an ensemble through the real pipeline stage on held-out meshes, and time it.

    python training/evaluate.py [--models DIR] [--n 10000] [--noise 0.003] [--density 3]

For each held-out mesh: sample a cloud, run ``dipole_rs._core.prepare`` (centroid-oriented
normals and patches, as inference sees them), then `dipole_rs.network.coherent_patches`, and
report the point-weighted patch coherence (share of a patch's points agreeing with the patch's
majority orientation) before and after the network, over the non-planar patches, and the time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import data  # noqa: E402


def coherence_by_patch(normals, true, labels, planar):
    agree = np.einsum("ij,ij->i", normals, true) > 0
    out = []
    for pid in np.flatnonzero(~planar):
        a = agree[labels == pid]
        if len(a):
            out.append((len(a), max(a.mean(), 1 - a.mean())))
    return np.array(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=None)
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--noise", type=float, default=0.003)
    ap.add_argument("--density", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--meshes", nargs="*", default=data.HELD_OUT_MESHES)
    args = ap.parse_args(argv)

    from dipole_rs import _core

    network = data.network
    t0 = time.time()
    ensemble = network.PatchEnsemble(args.models)
    load_s = time.time() - t0
    report = {"models": str(ensemble.models_dir), "members": len(ensemble), "load_seconds": round(load_s, 3), "meshes": {}}
    for name in args.meshes:
        mesh = data.sampling.load_mesh(data.MESH_DIR / name)
        pts, true = data.sampling.sample_cloud(mesh, args.n, noise=args.noise, density_ratio=args.density, seed=args.seed)
        prep = _core.prepare(pts)
        labels, planar = prep.labels, np.asarray(prep.planar, dtype=bool)
        before = coherence_by_patch(prep.normals, true, labels, planar)
        network.coherent_patches(prep.points, prep.normals, labels, planar, models_dir=args.models)  # warm
        t = time.time()
        normals, conf = network.coherent_patches(prep.points, prep.normals, labels, planar, models_dir=args.models)
        seconds = time.time() - t
        after = coherence_by_patch(normals, true, labels, planar)
        w = before[:, 0] if len(before) else np.ones(0)
        report["meshes"][name] = {
            "points": args.n, "patches": int(len(planar)), "nonplanar": int((~planar).sum()),
            "coherence_before": round(float(np.average(before[:, 1], weights=w)), 4) if len(before) else None,
            "coherence_after": round(float(np.average(after[:, 1], weights=w)), 4) if len(after) else None,
            "patches_99_before": round(float(np.mean(before[:, 1] >= 0.99)), 4) if len(before) else None,
            "patches_99_after": round(float(np.mean(after[:, 1] >= 0.99)), 4) if len(after) else None,
            "seconds": round(seconds, 3), "patches_per_second": round((~planar).sum() / max(seconds, 1e-9), 1),
            "mean_confidence": round(float(conf[np.isin(labels, np.flatnonzero(~planar))].mean()), 4) if (~planar).any() else None,
        }
        print(name, json.dumps(report["meshes"][name]), flush=True)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
