"""Orientation accuracy of dipole-rs against Open3D on the test meshes and thin shapes.

For every mesh of data/meshes under each mesh condition (clean, noisy-0.3, noisy-0.6 at ``--n``
points; sparse-1k: clean at 1000 points), every shape of `shapes.SHAPES` under the thin
conditions (thin, thin-noisy: walls of 2-3 spacings) and every shape of `shapes.WALL_SHAPES`
under the wall conditions (walls, walls-noisy: walls and gaps of 1, 1.5 and 2 spacings), a
seeded cloud is sampled with its true normals, then oriented by

* dipole-rs with its defaults, network on (the shipped ensemble; the column reads
  "unavailable" without models),
* dipole-rs, network off (the network-free patch coherence alone),
* Open3D: PCA normals (20 neighbours) + Hoppe MST orientation (k = 20), scored sign-free as
  ``max(outward, 1 - outward)`` because it cannot tell inside from outside.

Beside them, the thin-wall side rule alone (`dipole_rs.thin.side_evidence` on the unoriented
jet normals, `auto_k` neighbours): the share of points it has evidence for and the share of
those whose evidence has the right sign, in all and where it is strong (|evidence| >= 0.6).

dipole-rs is scored by its outward share (dot with the true normal > 0). A cloud whose
default dipole-rs outward share is below 0.5 is flagged "flipped as a whole".

    python bench/accuracy.py                       # everything, 10k points
    python bench/accuracy.py --quick               # 3 meshes, a few conditions and shapes, 5k
    python bench/accuracy.py --meshes cow,homer --conditions clean,thin --n 20000
    python bench/accuracy.py --conditions walls,walls-noisy --shapes plate-1,slabs-1.5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402  (puts the working tree's python/ first on sys.path)
from common import fmt, fmt_seconds  # noqa: E402

import dipole_rs  # noqa: E402  (the working tree's, after common)

QUICK_MESHES = ("cow", "fandisk", "teapot")
QUICK_CONDITIONS = ("clean", "noisy-0.3", "thin", "walls", "sparse-1k")
QUICK_SHAPES = ("two-plates", "hollow-box", "plate-1", "cup-1.5")

#: The thin-wall set (issue #10) over `shapes.WALL_SHAPES`: ``(noise, density ratio)``.
WALL_CONDITIONS = {
    "walls": (0.0, 1.0),
    "walls-noisy": (0.003, 1.0),
}
#: Mesh conditions at a fixed, small point count: ``name -> (noise, density ratio, points)``.
SPARSE_CONDITIONS = {
    "sparse-1k": (0.0, 1.0, 1000),
}
ALL_CONDITIONS = (list(common.CONDITIONS) + list(SPARSE_CONDITIONS) + list(common.THIN_CONDITIONS)
                  + list(WALL_CONDITIONS))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    all_conditions = ALL_CONDITIONS
    ap.add_argument("--meshes", help="comma-separated mesh stems (default: all of data/meshes)")
    ap.add_argument("--conditions", help=f"comma-separated, from {','.join(all_conditions)} (default: all)")
    ap.add_argument("--shapes", help="comma-separated shapes of shapes.py, original thin set and wall set "
                                     "(default: all; each condition uses those of its set)")
    ap.add_argument("--n", type=int, default=10_000, help="points per cloud (default 10000)")
    ap.add_argument("--k", type=int, default=None, help="neighbours for every method (default: dipole_rs.auto_k of each cloud, 20 unless it is noisy)")
    ap.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    ap.add_argument("--quick", action="store_true",
                    help=f"meshes {','.join(QUICK_MESHES)}, conditions clean,noisy-0.3 and thin shapes "
                         f"{','.join(QUICK_SHAPES)}, 5000 points (sparse-1k: 1000); writes accuracy-quick.md, not the README")
    ap.add_argument("--no-network", action="store_true", help="skip the network column")
    ap.add_argument("--no-open3d", action="store_true", help="skip the Open3D column")
    ap.add_argument("--no-side-rule", action="store_true", help="skip the thin-wall side rule's columns")
    ap.add_argument("--name", help="result file stem (default accuracy, or accuracy-quick with --quick)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="calls per method and cloud; the time shown is the fastest (default 3; the machines "
                         "these run on are shared, and a single call's time swings by tens of percent)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {args.repeats}")
    if args.quick:
        args.meshes = args.meshes or ",".join(QUICK_MESHES)
        args.conditions = args.conditions or ",".join(QUICK_CONDITIONS)
        args.shapes = args.shapes or ",".join(QUICK_SHAPES)
        if args.n == 10_000:
            args.n = 5_000
    args.meshes = args.meshes.split(",") if args.meshes else common.mesh_names()
    args.conditions = args.conditions.split(",") if args.conditions else all_conditions
    bad = [c for c in args.conditions if c not in all_conditions]
    if bad:
        ap.error(f"unknown conditions {bad}; choose from {all_conditions}")
    from shapes import ALL_SHAPES

    args.shapes = args.shapes.split(",") if args.shapes else list(ALL_SHAPES)
    bad = [s for s in args.shapes if s not in ALL_SHAPES]
    if bad:
        ap.error(f"unknown shapes {bad}; choose from {list(ALL_SHAPES)}")
    args.name = args.name or ("accuracy-quick" if args.quick else "accuracy")
    return args


def clouds(args):
    """Yield ``(kind, name, condition, closed, points, true_normals, extra)`` for every case."""
    mesh_conditions = {c: (*common.CONDITIONS[c], args.n) for c in args.conditions if c in common.CONDITIONS}
    mesh_conditions.update({c: SPARSE_CONDITIONS[c] for c in args.conditions if c in SPARSE_CONDITIONS})
    for name in args.meshes:
        mesh = common.load_mesh(name) if mesh_conditions else None
        for cond, (noise, density, n) in mesh_conditions.items():
            seed = common.stable_seed(name, cond, n, base=args.seed)
            p, q = common.cloud(mesh, n, noise, density, seed)
            yield "mesh", name, cond, mesh, p, q, {}
    from shapes import SHAPES, WALL_SHAPES, make_shape

    for shape_set, conditions in ((SHAPES, common.THIN_CONDITIONS), (WALL_SHAPES, WALL_CONDITIONS)):
        chosen = [c for c in args.conditions if c in conditions]
        if not chosen:
            continue
        for name in (s for s in args.shapes if s in shape_set):
            shape = make_shape(name, args.n)
            for cond in chosen:
                noise, density = conditions[cond]
                seed = common.stable_seed(name, cond, args.n, base=args.seed)
                p, q = common.cloud(shape.mesh, args.n, noise, density, seed)
                extra = {"thickness": shape.thickness, "spacings": shape.spacings, "description": shape.description}
                yield "shape", name, cond, shape.mesh, p, q, extra


def run_method(fn, points, truth, mesh=None, repeats=1):
    """Time one method, the fastest of `repeats` calls (the first call's normals are scored,
    and whether every call returned them is recorded); with a multi-component ``mesh``, also
    score each component."""
    try:
        normals, seconds = common.timed(fn, points)
        same = True
        for _ in range(repeats - 1):
            again, more = common.timed(fn, points)
            seconds = min(seconds, more)
            same = same and np.array_equal(again, normals)
    except Exception as exc:  # noqa: BLE001 - a crash is a result
        first = (str(exc).strip().splitlines() or [""])[0]
        return {"error": f"{type(exc).__name__}: {first[:160]}"}
    score = common.outward(normals, truth)
    out = {"outward": score, "sign_free": common.sign_free(score), "seconds": seconds, "calls": repeats,
           "same_every_call": bool(same)}
    if mesh is not None and mesh.body_count > 1:
        out["components"] = common.component_scores(mesh, points, normals, truth)
    return out


#: Evidence of the side rule at least this large in magnitude counts as strong.
STRONG_SIDE = 0.6


def side_rule(points, truth, k):
    """The thin-wall side rule alone: coverage and accuracy of `dipole_rs.thin.side_evidence` on
    the unoriented jet normals (``k`` neighbours), in all and where it is strong."""
    try:
        from dipole_rs import thin
    except ImportError as exc:
        return {"error": f"ImportError: {exc}"}
    normals = dipole_rs.estimate_normals(points, k=k).astype(np.float64)
    evidence, seconds = common.timed(thin.side_evidence, points, normals)
    right = np.sign(evidence) == np.sign(np.einsum("ij,ij->i", normals, truth))
    out = {"seconds": seconds}
    for key, said in (("", evidence != 0), ("strong_", np.abs(evidence) >= STRONG_SIDE)):
        out[key + "coverage"] = float(said.mean())
        out[key + "accuracy"] = float(right[said].mean()) if said.any() else None
    return out


def flipped_components(result):
    """Components (>= 2% of the points) whose outward share is below 0.5, for a result that
    is not flipped as a whole."""
    if "components" not in result or result.get("outward", 1.0) < 0.5:
        return []
    return [c for c in result["components"] if c["outward"] < 0.5]


def evaluate(args):
    network_reason = None if args.no_network else common.network_unavailable_reason()
    use_network = not args.no_network and network_reason is None
    if args.no_network:
        network_reason = "skipped (--no-network)"
    if network_reason:
        print(f"network column unavailable: {network_reason}")
    rows = []
    for kind, name, cond, mesh, p, q, extra in clouds(args):
        row = {"kind": kind, "name": name, "condition": cond, "closed": bool(mesh.is_watertight), "n": len(p),
               "held_out": name in common.HELD_OUT, "components": int(mesh.body_count), **extra}
        k = args.k if args.k is not None else dipole_rs.auto_k(p)
        row["k"] = k
        repeats = args.repeats
        row["dipole"] = run_method(lambda x: common.dipole_orient(x, k=args.k), p, q, mesh, repeats)
        if use_network:
            row["network"] = run_method(lambda x: common.dipole_orient(x, network=True, k=args.k), p, q, mesh, repeats)
        if not args.no_open3d:
            row["open3d"] = run_method(lambda x: common.open3d_orient(x, k=k, knn=k), p, q, repeats=repeats)
        if not args.no_side_rule:
            row["side"] = side_rule(p, q, k)
        primary = row["network" if use_network else "dipole"]
        row["flipped"] = primary.get("outward", 1.0) < 0.5
        row["flipped_components"] = flipped_components(primary)
        rows.append(row)
        print(_progress_line(row), flush=True)
    return rows, use_network, network_reason


def _progress_line(row):
    parts = [f"{row['name']:>16s} {row['condition']:<10s}"]
    for key in ("network", "dipole", "open3d"):
        r = row.get(key)
        if r is None:
            continue
        if "error" in r:
            parts.append(f"{key}: ERROR {r['error']}")
        else:
            score = r["sign_free"] if key == "open3d" else r["outward"]
            parts.append(f"{key}: {score:.4f} in {r['seconds']:.2f}s")
    side = row.get("side")
    if side is not None and "error" not in side:
        parts.append(f"side rule: {side['coverage']:.3f} covered, {fmt(side['accuracy'], 4)} right")
    if row["flipped"]:
        parts.append("FLIPPED AS A WHOLE")
    for c in row["flipped_components"]:
        parts.append(f"component flipped ({c['share']:.0%} of points, outward {c['outward']:.3f})")
    return "  ".join(parts)


def _cell(result, key):
    if result is None:
        return "—", "—"
    if "error" in result:
        return "error", "—"
    return fmt(result[key], 4), fmt_seconds(result["seconds"])


def _mean(rows, method, key):
    vals = [r[method][key] for r in rows if method in r and key in r[method]]
    return float(np.mean(vals)) if vals else None


def _side_cells(rows):
    """``covered / right`` of the side rule, all and strong: the mean share covered over `rows`
    and the share right among the covered points, weighted by coverage (pooled)."""
    cells = []
    for prefix in ("", "strong_"):
        sides = [r["side"] for r in rows if "side" in r and "error" not in r["side"]]
        if not sides:
            cells.append("—")
            continue
        coverage = np.array([s[prefix + "coverage"] for s in sides])
        accuracy = np.array([s[prefix + "accuracy"] or 0.0 for s in sides])
        pooled = float((coverage * accuracy).sum() / coverage.sum()) if coverage.sum() > 0 else None
        cells.append(f"{coverage.mean():.3f} / {fmt(pooled, 4)}")
    return cells


def _k_ranges(rows):
    out = {}
    for r in rows:
        out.setdefault(r["condition"], []).append(r["k"])
    return out


def _label(row):
    name = row["name"] + (" †" if row["held_out"] else "")
    if row["kind"] == "shape":
        name += f" ({row['spacings']:g} sp.)"
    return name


def _shape_tables(rows, primary):
    """Per thin or wall shape, a row: dipole-rs (`primary` column) and Open3D (sign-free) under
    each of its set's conditions; one table per shape set (thin, walls)."""
    by_name = {}
    for r in rows:
        if r["kind"] == "shape":
            by_name.setdefault(r["name"], {})[r["condition"]] = r
    groups = {}
    for name, per in by_name.items():
        groups.setdefault(tuple(per), []).append(name)
    tables = []
    for conds, names in groups.items():
        headers = ["shape"] + [f"{c}: dipole-rs" for c in conds] + [f"{c}: Open3D" for c in conds]
        table = [[name] + [fmt(by_name[name][c][primary].get("outward"), 4) if primary in by_name[name][c] else "—"
                           for c in conds]
                 + [fmt(by_name[name][c]["open3d"].get("sign_free"), 4) if "open3d" in by_name[name][c] else "—"
                    for c in conds] for name in names]
        tables.append(common.md_table(headers, table, ["l"] + ["r"] * (2 * len(conds))))
    return tables


def report(args, rows, use_network, network_reason, env):
    net_head = "dipole-rs (default: network on)" if use_network else "dipole-rs network on (unavailable)"
    headers = ["cloud", "condition", "closed", net_head, "time", "dipole-rs network off", "time",
               "Open3D sign-free", "time", "side rule: covered / right", "strong: covered / right", "note"]
    primary, other, primary_name, other_name = ("network", "dipole", "default run", "network-off run")
    if not use_network:
        primary, other, primary_name, other_name = ("dipole", "network", "network-off run", "network run")
    table = []
    for r in rows:
        nn, nt = _cell(r.get("network"), "outward")
        d, dt = _cell(r.get("dipole"), "outward")
        o, ot = _cell(r.get("open3d"), "sign_free")
        note = []
        if r["flipped"]:
            note.append(f"**flipped as a whole** (sign-free {r[primary]['sign_free']:.4f})"
                        + ("" if r["closed"] else "; open surface: outward is a convention"))
        for c in r["flipped_components"]:
            note.append(f"a component with {c['share']:.0%} of the points flipped (outward {c['outward']:.3f})")
        if other in r and r[other].get("outward", 1.0) < 0.5:
            note.append(f"{other_name} flipped as a whole")
        for c in flipped_components(r.get(other, {})):
            note.append(f"{other_name}: a component with {c['share']:.0%} of the points flipped")
        for key in ("network", "dipole", "open3d"):
            if key in r and "error" in r[key]:
                note.append(f"{key}: {r[key]['error']}")
        table.append([_label(r), r["condition"], "yes" if r["closed"] else "no", nn, nt, d, dt, o, ot,
                      *_side_cells([r]), "; ".join(note)])

    def mean_row(label, subset):
        mt = lambda m: fmt_seconds(_mean(subset, m, "seconds"))  # noqa: E731
        return [f"**{label}**", "", "", fmt(_mean(subset, "network", "outward"), 4), mt("network"),
                fmt(_mean(subset, "dipole", "outward"), 4), mt("dipole"),
                fmt(_mean(subset, "open3d", "sign_free"), 4), mt("open3d"), *_side_cells(subset),
                f"{sum(r['flipped'] for r in subset)} of {len(subset)} flipped as a whole, "
                f"{sum(bool(r['flipped_components']) for r in subset)} with a flipped component"]

    conds = list(dict.fromkeys(r["condition"] for r in rows))
    summary = [mean_row(f"mean {c}", [r for r in rows if r["condition"] == c]) for c in conds]
    held = [r for r in rows if r["held_out"]]
    if held:
        summary.append(mean_row("mean held-out meshes †", held))
    summary.append(mean_row("mean all", rows))
    align = ["l", "l", "l"] + ["r"] * 8 + ["l"]
    full = md_full = common.md_table(headers, table + summary, align)
    summary_table = common.md_table(["", "", "", *headers[3:]], summary, align)
    flipped = [r for r in rows if r["flipped"]]

    k_text = (f"k = {args.k} for every method" if args.k is not None else
              "k = `dipole_rs.auto_k` of each cloud (the library's default) for every method, Open3D's normals and MST included: "
              + ", ".join(f"{c} {min(ks)}-{max(ks)}" for c, ks in _k_ranges(rows).items()))
    legend = (f"{args.n} points per cloud (sparse-1k: 1000), {k_text}; seeded (base seed {args.seed}). "
              "dipole-rs columns: share of points whose normal points outward (dot with the true face "
              "normal > 0). Open3D (PCA normals + Hoppe MST, `orient_normals_consistent_tangent_plane`) "
              "cannot tell inside from outside, so it is scored sign-free, `max(outward, 1 - outward)`; its "
              "time covers normal estimation and orientation. Times are wall clock, the fastest of "
              f"{args.repeats} calls of each method on each cloud (the machine is shared: a single call's time swings). "
              "Side rule: `dipole_rs.thin.side_evidence` alone on the unoriented jet normals (the evidence "
              "`orient`'s thin-wall stage starts from), the share of points it gives evidence for and the share of those it gets right, "
              f"in all and where |evidence| >= {STRONG_SIDE:g} (mean rows: mean coverage, accuracy pooled over the covered points). "
              "Conditions: clean (no noise, uniform density); noisy-0.3 / noisy-0.6 (Gaussian noise of "
              "0.3% / 0.6% of the bounding-box diagonal, tenfold non-uniform density); sparse-1k (the meshes "
              "clean at 1000 points); thin / thin-noisy (the thin shapes of `bench/shapes.py`, walls and gaps "
              "of the listed number of point spacings, uniform density, no noise / 0.3% noise); walls / "
              "walls-noisy (the thin-wall set of `bench/shapes.py`: plates, slabs, cups, open hemispherical "
              "shells, combs, trays, fins and bent sheets with walls and gaps of 1, 1.5 and 2 spacings, "
              "uniform density, no noise / 0.3% noise). † held-out mesh (never used in training).")
    if not use_network:
        legend += f" Network column unavailable: {network_reason}."
    flip_text = (f"Clouds flipped as a whole by the dipole-rs {primary_name}: "
                 + ", ".join(f"{r['name']} ({r['condition']}, outward {r[primary]['outward']:.4f})" for r in flipped) + "."
                 if flipped else f"No cloud was flipped as a whole by the dipole-rs {primary_name}.")
    if args.repeats > 1:
        varied = [f"{r['name']} ({r['condition']}, {key})" for r in rows for key in ("dipole", "network")
                  if r.get(key, {}).get("same_every_call") is False]
        flip_text += (f" dipole-rs returned the same normals in all {args.repeats} calls on every cloud (deterministic)."
                      if not varied else " dipole-rs's normals **differed between calls** on: " + ", ".join(varied) + ".")
    comp = [r for r in rows if r["flipped_components"]]
    if comp:
        flip_text += (" Clouds with a whole connected component (of the source mesh, >= 2% of the points) "
                      "flipped while the rest is right: "
                      + ", ".join(f"{r['name']} ({r['condition']}, "
                                  + "/".join(f"{c['share']:.0%}" for c in r["flipped_components"]) + ")"
                                  for r in comp) + ".")
    md = "\n\n".join([
        "# Orientation accuracy",
        f"_{common.environment_line(env)}_",
        legend,
        md_full,
        flip_text,
    ])
    per_shape = _shape_tables(rows, primary)
    readme_md = "\n\n".join([summary_table, legend + " Full table: `bench/results/accuracy.md`.", flip_text]
                            + (["Per thin and wall shape (dipole-rs default path; Open3D sign-free):", *per_shape]
                               if per_shape else []))
    raw = {"environment": env, "args": {k: v for k, v in vars(args).items()}, "network_unavailable": network_reason,
           "rows": rows}
    if args.quick or args.name != "accuracy":
        path = common.write_result(args.name, md, raw)
        print(f"wrote {path.relative_to(common.REPO)} and {args.name}.json (README not updated for this run)")
    else:
        common.publish("accuracy", md, readme_md, raw)
    print()
    print(full)
    print()
    print(flip_text)
    return md


def main(argv=None):
    args = parse_args(argv)
    env = common.environment()
    print(common.environment_line(env))
    rows, use_network, reason = evaluate(args)
    report(args, rows, use_network, reason, env)


if __name__ == "__main__":
    main()
