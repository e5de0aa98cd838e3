"""Scaling of dipole-rs with the cloud size, against Open3D's Hoppe MST orientation.

For each size a uniform cloud with light noise (`--noise`, default 0.03% of the bounding-box diagonal) is sampled
on the chosen mesh(es), in chunks, and cached under ``bench/.cache/``. Each method then runs in
a fresh Python process, which reports its wall time (the orientation call only: no imports, no
loading), its peak resident set size (``VmHWM`` of the child, read by itself: interpreter, library, input
cloud and everything the method allocated) and its accuracy (dipole-rs: outward share;
Open3D: sign-free, ``max(outward, 1 - outward)``). Open3D runs up to ``--o3d-max`` points.

    python bench/scaling.py                                 # 10k, 100k, 1M, 10M; Open3D to 1M
    python bench/scaling.py --sizes 10000,100000 --o3d-max 100000
    python bench/scaling.py --meshes bumpy-cube,cheburashka --repeats 3

Results are written after every size, so an interrupted run keeps what it measured.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

import dipole_rs  # noqa: E402  (the working tree's, after common)
from common import fmt, fmt_count, fmt_seconds  # noqa: E402

DEFAULT_SIZES = "10000,100000,1000000,10000000"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help=f"comma-separated point counts (default {DEFAULT_SIZES})")
    ap.add_argument("--o3d-max", type=int, default=1_000_000, help="largest size Open3D runs at (default 1000000)")
    ap.add_argument("--meshes", default="bumpy-cube", help="comma-separated mesh stems (default bumpy-cube)")
    ap.add_argument("--noise", type=float, default=0.0003, help="noise, fraction of the bbox diagonal (default 0.0003: at 10M points 0.1%% is over twice the point spacing, and 20-neighbour normals are then noise whatever the orientation)")
    ap.add_argument("--k", type=int, default=None, help="neighbours for both methods (default: the k dipole-rs picks itself, dipole_rs.auto_k)")
    ap.add_argument("--no-network", dest="network", action="store_false",
                    help="run dipole-rs with network=False (default: the library's default, network on)")
    ap.add_argument("--repeats", type=int, default=1, help="fresh-process runs per point; the fastest is kept")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds before a run is killed (default 3600)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-plot", action="store_true", help="skip scaling.png")
    ap.add_argument("--name", default="scaling", help="result file stem (default scaling; README only for it)")
    args = ap.parse_args(argv)
    args.sizes = [int(float(s)) for s in args.sizes.split(",")]
    args.meshes = args.meshes.split(",")
    for m in args.meshes:
        common.mesh_path(m)
    return args


def best(runs):
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return runs[-1]
    out = dict(min(ok, key=lambda r: r["seconds"]))
    out["all_seconds"] = [r["seconds"] for r in ok]
    out["peak_rss_mib"] = max(r["peak_rss_mib"] for r in ok)
    return out


def measure(args, mesh, n):
    pts, nrm = common.cached_cloud("scaling", mesh, n, noise=args.noise, seed=args.seed)
    # dipole-rs picks its own k when --k is not given (its time includes that); Open3D gets the same.
    k = args.k if args.k is not None else dipole_rs.auto_k(np.load(pts, mmap_mode="r"))
    row = {"mesh": mesh, "n": n, "k": k}
    kwargs = {"k": args.k, "network": args.network}
    row["dipole"] = best([common.run_isolated("dipole", pts, nrm, timeout=args.timeout, **kwargs)
                          for _ in range(args.repeats)])
    if n <= args.o3d_max:
        row["open3d"] = best([common.run_isolated("open3d", pts, nrm, timeout=args.timeout, k=k)
                              for _ in range(args.repeats)])
    d, o = row["dipole"], row.get("open3d")
    if o and "error" not in d and "error" not in o:
        row["ratio"] = d["seconds"] / o["seconds"]
    return row


def _rss(r):
    if r is None or "error" in r:
        return "—"
    return f"{r['peak_rss_mib']:.0f} MiB (+{r['peak_rss_mib'] - r['base_rss_mib']:.0f})"


def _time(r):
    if r is None:
        return "not run"
    if "error" in r:
        return r["error"]
    return fmt_seconds(r["seconds"])


def table(rows):
    headers = ["points", "mesh", "k", "dipole-rs time", "dipole-rs peak RSS", "dipole-rs outward",
               "Open3D time", "Open3D peak RSS", "Open3D sign-free", "time dipole-rs / Open3D"]
    body = []
    for r in rows:
        d, o = r["dipole"], r.get("open3d")
        body.append([fmt_count(r["n"]), r["mesh"], str(r.get("k", "—")), _time(d), _rss(d),
                     fmt(d.get("outward"), 4) if "error" not in d else "—",
                     _time(o) if o is not None else "not run", _rss(o),
                     fmt(o.get("sign_free"), 4) if o and "error" not in o else "—",
                     f"{r['ratio']:.2f}×" if "ratio" in r else "—"])
    return common.md_table(headers, body)


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(11, 4.2))
    for mesh in dict.fromkeys(r["mesh"] for r in rows):
        for key, label, style in (("dipole", "dipole-rs", "o-"), ("open3d", "Open3D (Hoppe MST)", "s--")):
            pts = [(r["n"], r[key]) for r in rows if r["mesh"] == mesh and key in r and "error" not in r[key]]
            if not pts:
                continue
            xs = [n for n, _ in pts]
            suffix = f" ({mesh})" if len({r['mesh'] for r in rows}) > 1 else ""
            ax_t.plot(xs, [x["seconds"] for _, x in pts], style, label=label + suffix)
            ax_m.plot(xs, [x["peak_rss_mib"] for _, x in pts], style, label=label + suffix)
    for ax, ylabel in ((ax_t, "wall time (s)"), (ax_m, "peak RSS of the process (MiB)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("points")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    ax_t.set_title("Orientation time")
    ax_m.set_title("Peak memory")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def publish(args, rows, env, final):
    tbl = table(rows)
    legend = (f"Uniform clouds sampled on {', '.join(args.meshes)} with {args.noise * 100:.2g}% noise (of the bounding-box diagonal), "
              f"{'k = ' + str(args.k) if args.k else 'k as dipole-rs picks it (dipole_rs.auto_k, which grows once the noise is a large share of the spacing), the same for Open3D'}, "
              f"dipole-rs network {'on' if args.network else 'off'}. Each entry is a fresh Python process "
              f"({args.repeats} run(s), fastest kept); time is the orientation call only, peak RSS is the "
              "child's own high-water mark `VmHWM` (interpreter, library and input cloud included; in brackets the growth "
              "over the state after import and loading). Open3D: `estimate_normals` (20 neighbours) + "
              "`orient_normals_consistent_tangent_plane(k)`, timed together, scored sign-free "
              f"(it cannot tell inside from outside); run up to {fmt_count(args.o3d_max)} points.")
    md = "\n\n".join(["# Scaling", f"_{common.environment_line(env)}_", legend, tbl]
                     + ([] if args.no_plot else ["![time and memory against points](scaling.png)"]))
    raw = {"environment": env, "args": vars(args), "rows": rows}
    if not args.no_plot and rows:
        common.RESULTS.mkdir(parents=True, exist_ok=True)
        plot(rows, common.RESULTS / f"{args.name}.png")
    if final and args.name == "scaling":
        readme_md = "\n\n".join([tbl, legend + " Plot and raw numbers: `bench/results/scaling.*`."])
        common.publish("scaling", md.replace("](scaling.png)", f"]({args.name}.png)"), readme_md, raw)
    else:
        common.write_result(args.name, md.replace("](scaling.png)", f"]({args.name}.png)"), raw)
    return tbl


def main(argv=None):
    args = parse_args(argv)
    env = common.environment()
    print(common.environment_line(env))
    rows = []
    for mesh in args.meshes:
        for n in args.sizes:
            row = measure(args, mesh, n)
            rows.append(row)
            d, o = row["dipole"], row.get("open3d")
            print(f"{mesh} {fmt_count(n):>5s}: dipole-rs {_time(d)} {_rss(d)} outward {d.get('outward', float('nan')):.4f}"
                  + (f" | Open3D {_time(o)} {_rss(o)} sign-free {o.get('sign_free', float('nan')):.4f}" if o else ""),
                  flush=True)
            publish(args, rows, env, final=False)
    tbl = publish(args, rows, env, final=True)
    print()
    print(tbl)


if __name__ == "__main__":
    main()
