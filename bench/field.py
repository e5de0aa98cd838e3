"""Field micro-benchmark: Barnes-Hut tree against direct summation.

Sources are points sampled (no noise, uniform) on a mesh with their true outward normals; the
weights of `dipole_field` and the areas of `winding_number` are the points' areas
(``dipole_rs.field.point_areas``). Queries are a fixed, seeded mix of two sets:

* ``volume``: uniform in the sources' bounding box enlarged by 10% on each side,
* ``near``: source points moved along their normal by 0.2% - 1% of the box diagonal (either
  side), where the tree's approximation is hardest.

For every source size the script measures queries per second of `dipole_field` and
`winding_number` at the library's default opening angle and at ``theta=0`` (exact direct
summation). Query counts grow until a call takes about ``--tree-target`` seconds (tree) or
would exceed ``--direct-budget`` seconds (direct); only measured numbers are reported, nothing
is extrapolated. The tree's error is measured against the direct result on the queries of the
largest direct call: relative error ``|E_tree - E_direct| / |E_direct|`` of the field and
absolute error of the winding number (median, 95th percentile, max), per query set, for the
true normals and for the same normals with random signs (the outward field cancels away from a
closed surface, so relative errors there are against a tiny |E|).

    python bench/field.py                 # sources 10k, 100k, 1M
    python bench/field.py --quick         # sources 10k, 50k, short budgets
    python bench/field.py --sources 100000 --direct-budget 30
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import fmt_count, fmt_seconds  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources", default="10000,100000,1000000", help="comma-separated source counts")
    ap.add_argument("--mesh", default="bumpy-cube", help="mesh the sources are sampled on (default bumpy-cube)")
    ap.add_argument("--theta", type=float, default=None, help="tree opening angle (default: the library's)")
    ap.add_argument("--tree-target", type=float, default=2.0, help="seconds a tree call should take (default 2)")
    ap.add_argument("--direct-budget", type=float, default=10.0,
                    help="most seconds a direct call may be expected to take (default 10)")
    ap.add_argument("--max-queries", type=int, default=1_000_000, help="largest query set (default 1000000)")
    ap.add_argument("--error-queries", type=int, default=5000,
                    help="most queries in the error statistics (default 5000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true",
                    help="sources 10k,50k, tree target 0.3 s, direct budget 2 s, 100k queries at most; "
                         "writes field-quick.md, not the README")
    ap.add_argument("--name", help="result file stem (default field, or field-quick with --quick)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sources = "10000,50000"
        args.tree_target, args.direct_budget, args.max_queries = 0.3, 2.0, 100_000
    args.sources = [int(float(s)) for s in args.sources.split(",")]
    args.name = args.name or ("field-quick" if args.quick else "field")
    return args


def make_queries(points, normals, m, seed):
    """``(queries, kind)``: a shuffled half-and-half mix of volume and near-surface queries."""
    rng = np.random.default_rng(seed)
    lo, hi = points.min(axis=0), points.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    pad = 0.1 * (hi - lo)
    half = m // 2
    volume = rng.uniform(lo - pad, hi + pad, size=(half, 3))
    idx = rng.integers(0, len(points), size=m - half)
    offset = rng.uniform(0.002, 0.01, size=m - half) * diag * rng.choice([-1.0, 1.0], size=m - half)
    near = points[idx] + offset[:, None] * normals[idx]
    queries = np.concatenate([volume, near])
    kind = np.array(["volume"] * half + ["near"] * (m - half))
    order = rng.permutation(m)
    return np.ascontiguousarray(queries[order]), kind[order]


def calls(name, points, normals, areas):
    import dipole_rs

    if name == "dipole_field":
        return lambda q, theta: dipole_rs.dipole_field(q, points, normals, areas, theta=theta)
    return lambda q, theta: dipole_rs.winding_number(q, points, normals, areas=areas, theta=theta)


def throughput(fn, queries, theta, target, budget=None):
    """Grow the query count until one call takes about ``target`` seconds (or, with
    ``budget``, until the next call would be expected to exceed it). Returns the last
    measurement ``(m, seconds, result)``."""
    m = 16 if theta == 0 else 1024
    m = min(m, len(queries))
    while True:
        t0 = time.perf_counter()
        out = fn(queries[:m], theta)
        dt = time.perf_counter() - t0
        if m >= len(queries):
            return m, dt, out
        limit = budget if budget is not None else target
        grow = (0.8 * limit / dt) if dt > 0 else 16.0
        if dt >= target or grow < 1.5:
            return m, dt, out
        m = int(min(len(queries), m * min(grow, 16.0)))


def stats(x):
    x = np.asarray(x, dtype=np.float64)
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(np.max(x)), "count": len(x)}


def error_stats(name, tree, direct, kind):
    """Per query set (volume, near, all): statistics of the tree's error against direct. The
    field's error is relative, ``|E_tree - E_direct| / |E_direct|``, with ``scaled_max`` the
    largest ``|E_tree - E_direct|`` over the RMS of ``|E_direct|`` in the set; the winding
    number's error is absolute."""
    if name == "dipole_field":
        diff = np.linalg.norm(tree - direct, axis=1)
        mag = np.linalg.norm(direct, axis=1)
        err = diff / np.maximum(mag, 1e-300)
    else:
        diff = err = np.abs(tree - direct)
        mag = np.abs(direct)
    out = {}
    for k in ("volume", "near", "all"):
        sel = np.ones(len(kind), bool) if k == "all" else kind == k
        if not np.any(sel):
            continue
        out[k] = stats(err[sel])
        out[k]["scaled_max"] = float(diff[sel].max() / max(np.sqrt(np.mean(mag[sel] ** 2)), 1e-300))
    return out


def run_size(args, n, theta):
    import dipole_rs
    from dipole_rs.field import point_areas

    pts_path, nrm_path = common.cached_cloud("field", args.mesh, n, noise=0.0, seed=args.seed)
    points = np.load(pts_path)
    normals = np.load(nrm_path).astype(np.float64)
    areas, t_areas = common.timed(point_areas, points)
    queries, kind = make_queries(points, normals, args.max_queries, common.stable_seed("queries", n, base=args.seed))
    result = {"sources": n, "areas_seconds": t_areas, "functions": {}}
    signs = np.random.default_rng(common.stable_seed("signs", n, base=args.seed)).choice([-1.0, 1.0], size=n)
    flipped = normals * signs[:, None]
    for name in ("dipole_field", "winding_number"):
        fn = calls(name, points, normals, areas)
        _, t_one = common.timed(fn, queries[:1], theta)  # one query: setup (tree build, conversions)
        m_t, s_t, _ = throughput(fn, queries, theta, args.tree_target)
        m_d, s_d, direct = throughput(fn, queries, 0.0, args.direct_budget, budget=args.direct_budget)
        e = min(m_d, args.error_queries)
        errors = {"oriented": error_stats(name, fn(queries[:e], theta), direct[:e], kind[:e])}
        fn_random = calls(name, points, flipped, areas)
        errors["random-sign"] = error_stats(name, fn_random(queries[:e], theta), fn_random(queries[:e], 0.0), kind[:e])
        result["functions"][name] = {
            "tree": {"theta": theta, "queries": m_t, "seconds": s_t, "qps": m_t / s_t, "one_query_seconds": t_one},
            "direct": {"theta": 0.0, "queries": m_d, "seconds": s_d, "qps": m_d / s_d},
            "error": errors,
        }
        a = errors["oriented"]["all"]
        print(f"{fmt_count(n):>5s} {name:14s} tree {m_t / s_t:12,.0f} q/s ({m_t} q in {s_t:.2f}s, 1 query "
              f"{t_one * 1000:.0f} ms) | direct {m_d / s_d:10,.0f} q/s ({m_d} q in {s_d:.2f}s) | "
              f"err median {a['median']:.2e} p95 {a['p95']:.2e} max {a['max']:.2e}", flush=True)
    del dipole_rs
    return result


def _e(x):
    return f"{x:.2e}"


def tables(results):
    head = ["sources", "function", "tree queries/s", "direct queries/s", "speed-up", "tree: 1-query call",
            "measured on (tree / direct)"]
    rows = []
    for r in results:
        for name, f in r["functions"].items():
            t, d = f["tree"], f["direct"]
            rows.append([fmt_count(r["sources"]), f"`{name}`", f"{t['qps']:,.0f}", f"{d['qps']:,.0f}",
                         f"{t['qps'] / d['qps']:.0f}×", fmt_seconds(t["one_query_seconds"]),
                         f"{t['queries']:,} q in {fmt_seconds(t['seconds'])} / {d['queries']:,} q in {fmt_seconds(d['seconds'])}"])
    speed = common.md_table(head, rows)
    head = ["sources", "normals", "query set", "queries", "field rel. error median", "p95", "max",
            "field max error / RMS", "winding abs. error median", "p95", "max"]
    rows = []
    for r in results:
        ef, ew = r["functions"]["dipole_field"]["error"], r["functions"]["winding_number"]["error"]
        for mode in ("oriented", "random-sign"):
            for k in ("volume", "near"):
                if k not in ef[mode]:
                    continue
                a, b = ef[mode][k], ew[mode].get(k, {})
                rows.append([fmt_count(r["sources"]), mode, k, a["count"], _e(a["median"]), _e(a["p95"]),
                             _e(a["max"]), _e(a["scaled_max"]), _e(b["median"]), _e(b["p95"]), _e(b["max"])])
    error = common.md_table(head, rows)
    return speed, error


def main(argv=None):
    args = parse_args(argv)
    from dipole_rs.field import DEFAULT_THETA

    theta = DEFAULT_THETA if args.theta is None else args.theta
    env = common.environment()
    print(common.environment_line(env))
    results = [run_size(args, n, theta) for n in args.sources]
    speed, error = tables(results)
    legend = (f"Sources sampled on {args.mesh} (uniform, no noise) with their true normals and point areas; "
              f"tree at theta = {theta} (the library default{'' if args.theta is None else ' overridden'}) against "
              f"theta = 0 (direct summation). Queries: half uniform in the enlarged bounding box (`volume`), half "
              f"0.2-1% of the diagonal off the surface (`near`). Query counts grow until a tree call takes about "
              f"{args.tree_target:g} s or a direct call would pass {args.direct_budget:g} s; throughput is that last "
              f"measured call (tree build included), nothing extrapolated. Errors: tree against direct on the "
              f"queries of the last direct call (at most {args.error_queries}), with the true (outward) normals and with "
              f"random signs. With outward normals on a closed surface the exact field nearly cancels away from the "
              f"surface (E is proportional to the gradient of a winding number that is constant there), so `volume` relative errors are "
              f"relative to a tiny |E|; the column 'field max error / RMS' divides by the set's RMS |E| instead.")
    md = "\n\n".join(["# Field evaluation: tree against direct", f"_{common.environment_line(env)}_", legend,
                      "## Throughput", speed, "## Tree error", error])
    raw = {"environment": env, "args": vars(args), "theta": theta, "results": results}
    if args.quick or args.name != "field":
        path = common.write_result(args.name, md, raw)
        print(f"wrote {path.relative_to(common.REPO)} and {args.name}.json (README not updated for this run)")
    else:
        common.publish("field", md, "\n\n".join([speed, error, legend]), raw)
    print()
    print(speed)
    print()
    print(error)


if __name__ == "__main__":
    main()
