"""Tiled orientation on Dask (`dipole_rs.distributed.orient_tiled`) against one machine.

Three measurements, each run in fresh processes (a default `LocalCluster`: one worker process
per core, one thread each):

* agreement: for each shape and size, the single-machine `dipole_rs.orient` and the tiled
  path on the same cloud: share of points whose signs agree, outward accuracy of both, time,
  peak RSS (the single process; the tiled client and its largest worker);
* halo sweep: agreement against the halo width (in point spacings), at the smallest size;
* memory: the largest worker's peak RSS for several tile sizes at several cloud sizes (it
  should follow the tile size, not the cloud size);
* big (``--big N``): N points of synthetic terrain written as LAZ tiles first (not timed),
  then oriented from and written to LAZ tiles through the local cluster; wall time, peak RSS
  of the whole process tree (client + scheduler + workers, sampled every 0.5 s), outward.

Shapes: ``bumpy-cube`` (uniform samples with 0.03% noise, as bench/scaling.py),
``terrain`` (a synthetic height field, 4 points per m^2, z noise 2 cm, true normals from
the gradient) and ``room-scan`` (a room scanned from inside, `room_scan`: "outward" is then
facing the scanner; no hint is given, the scan is found in the geometry).

    python bench/tiled.py --sizes 2000000,10000000 --halos 4,8,16 --memory-tiles 500000,1500000
    python bench/tiled.py --big 100000000 --big-tiles 100
    python bench/tiled.py --publish-only          # rebuild tiled.md and the README section

Rows are merged into bench/results/tiled.json after every run, so runs can be split.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from common import fmt, fmt_count, fmt_seconds  # noqa: E402

NAME = "tiled"
TERRAIN_DENSITY = 4.0  # points per square metre
TERRAIN_NOISE = 0.02  # metres


# --------------------------------------------------------------------------------------------
# Clouds


def terrain_height(x, y):
    """A synthetic height field (metres) and its gradient: hills, ridges and small bumps."""
    h = (8 * np.sin(x / 60) * np.cos(y / 45) + 3 * np.sin(x / 17 + y / 23) + 0.8 * np.sin(x / 5.3) * np.sin(y / 4.1))
    hx = 8 / 60 * np.cos(x / 60) * np.cos(y / 45) + 3 / 17 * np.cos(x / 17 + y / 23) + 0.8 / 5.3 * np.cos(x / 5.3) * np.sin(y / 4.1)
    hy = -8 / 45 * np.sin(x / 60) * np.sin(y / 45) + 3 / 23 * np.cos(x / 17 + y / 23) + 0.8 / 4.1 * np.sin(x / 5.3) * np.cos(y / 4.1)
    return h, hx, hy


def terrain_normals(points):
    _, hx, hy = terrain_height(points[:, 0], points[:, 1])
    up = np.stack([-hx, -hy, np.ones(len(points))], axis=1)
    return (up / np.linalg.norm(up, axis=1, keepdims=True)).astype(np.float32)


def terrain_box(rng, n, x0, x1, y0, y1):
    x = rng.uniform(x0, x1, n)
    y = rng.uniform(y0, y1, n)
    h, _, _ = terrain_height(x, y)
    return np.stack([x, y, h + rng.normal(0, TERRAIN_NOISE, n)], axis=1)


def room_scan(n, seed=0):
    """A room scanned from inside (`captures.terrestrial_scan`, about `n` rays: the step from
    the lattice's 360 x 140 degrees), in the scanner's coordinates, its rows shuffled (as a
    cloud re-sorted after the scan is: the tiled path's global sample then keeps no lattice of
    rays). Normals: the true ones, facing the scanner."""
    from dipole_rs import captures

    step = float(np.sqrt(360.0 * 140.0 / n))
    scan = captures.terrestrial_scan(captures.room_scene(seed=seed), (0.3, -0.2, 1.5), step_deg=step, seed=seed)
    order = np.random.default_rng(seed).permutation(len(scan.points))
    return scan.points[order], scan.normals[order].astype(np.float32)


def cached(shape, n, seed=0):
    """Paths (points.npy, normals.npy) of a cached cloud."""
    if shape == "room-scan":
        return common.cached_arrays(f"tiled-room-scan-n{n}-seed{seed}", lambda: room_scan(n, seed))
    if shape != "terrain":
        return common.cached_cloud("scaling", shape, n, noise=0.0003, seed=seed)

    def make():
        side = np.sqrt(n / TERRAIN_DENSITY)
        points = terrain_box(np.random.default_rng(seed), n, 0, side, 0, side)
        return points, terrain_normals(points)

    return common.cached_arrays(f"tiled-terrain-n{n}-seed{seed}", make)


def _write_laz_tile(job):
    import laspy

    path, n, box, seed = job
    if Path(path).exists():
        return
    points = terrain_box(np.random.default_rng(seed), n, *box)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales = [0.001] * 3
    header.offsets = [0.0, 0.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.random.default_rng(seed + 1).integers(0, 4096, n).astype(np.uint16)
    las.classification = np.full(n, 2, np.uint8)  # ground
    tmp = str(path) + ".tmp.laz"
    las.write(tmp)
    os.replace(tmp, path)


def laz_tiles(n, tiles):
    """A folder of about `tiles` LAZ terrain tiles holding `n` points in all (generated once)."""
    from multiprocessing import Pool

    grid = max(1, int(round(np.sqrt(tiles))))
    folder = common.CACHE / f"tiled-laz-n{n}-g{grid}"
    folder.mkdir(parents=True, exist_ok=True)
    side = np.sqrt(n / TERRAIN_DENSITY)
    step = side / grid
    per = n // (grid * grid)
    jobs = []
    for i in range(grid):
        for j in range(grid):
            count = per + (1 if i * grid + j < n - per * grid * grid else 0)
            jobs.append((folder / f"tile_{i:02d}_{j:02d}.laz", count, (i * step, (i + 1) * step, j * step, (j + 1) * step),
                         common.stable_seed("laz", n, i, j)))
    start = time.perf_counter()
    with Pool(min(2, os.cpu_count() or 1)) as pool:
        pool.map(_write_laz_tile, jobs)
    print(f"LAZ tiles ready in {folder} ({time.perf_counter() - start:.0f} s)", flush=True)
    return folder


# --------------------------------------------------------------------------------------------
# Child processes


def _peak_kib():
    return common._peak_rss_kib()


def child(spec):
    """Run one measurement (in a fresh interpreter); returns a JSON-able dict."""
    import dipole_rs
    from dipole_rs import distributed

    if spec["mode"] in ("single", "tiled"):
        points = np.load(spec["points"])
        start = time.perf_counter()
        if spec["mode"] == "single":
            normals = dipole_rs.orient(points)
            out = {}
        else:
            if spec.get("halo_spacings"):
                distributed.HALO_SPACINGS = spec["halo_spacings"]
            client = None
            if spec.get("flip"):
                # Every other tile comes back flipped, as a tile oriented the wrong way round
                # would: the halos alone must put them right. In-process workers, so that the
                # patched function is the one they run.
                from dask.distributed import Client

                client = Client(processes=False, n_workers=2, threads_per_worker=1, dashboard_address=":0")
                original = distributed._orient_tile

                def flipped(tile, *a, **k):
                    summary, payload = original(tile, *a, **k)
                    if tile.index % 2 == 1 and summary["records"] is not None:
                        payload = dict(payload, normals=-payload["normals"])
                        summary = dict(summary, records=dict(summary["records"], normals=-summary["records"]["normals"]),
                                       moments=(summary["moments"][0], -summary["moments"][1]))
                    return summary, payload

                distributed._orient_tile = flipped
            normals, report = distributed.orient_tiled(points, tile_size=spec["tile_size"], client=client,
                                                       return_report=True)
            out = {"report": _slim(report)}
        out["seconds"] = time.perf_counter() - start
        out["peak_rss_mib"] = _peak_kib() / 1024
        del points
        np.save(spec["save"], normals)
        out["outward"] = common.outward(normals, np.load(spec["normals"]))
        return out
    if spec["mode"] == "big":
        import psutil

        me = psutil.Process()
        peak = [0]
        stop = threading.Event()

        def watch():
            ticks = 0
            while not stop.wait(0.5):
                try:
                    total = me.memory_info().rss + sum(c.memory_info().rss for c in me.children(recursive=True))
                except psutil.Error:
                    continue
                peak[0] = max(peak[0], total)
                ticks += 1
                if log is not None and ticks % 60 == 0:
                    log.write(f"peak RSS of the process tree so far: {peak[0] / 2**20:.0f} MiB\n")
                    log.flush()

        log = open(spec["log"], "a") if spec.get("log") else None
        thread = threading.Thread(target=watch, daemon=True)
        thread.start()
        out_dir = Path(spec["out_dir"])
        out_dir.mkdir(parents=True, exist_ok=True)
        lines = []

        def progress(info):
            lines.append(info.line())
            if log is not None:  # kept as it goes: a run cut short still shows its rate
                log.write(info.line() + "\n")
                log.flush()

        start = time.perf_counter()
        _, report = distributed.orient_tiled(spec["folder"], out_dir=out_dir, tile_size=spec["tile_size"],
                                             progress=progress, return_report=True)
        seconds = time.perf_counter() - start
        stop.set()
        thread.join()
        # Verification, not timed: every written tile against the height field's normals.
        from dipole_rs.io import read_point_cloud

        good = total = 0
        for path in sorted(out_dir.glob("*.laz")):
            cloud = read_point_cloud(path)
            good += int(np.sum(np.einsum("ij,ij->i", cloud.normals, terrain_normals(cloud.points)) > 0))
            total += len(cloud.points)
        return {"seconds": seconds, "peak_tree_rss_mib": peak[0] / 2**20, "client_peak_rss_mib": _peak_kib() / 1024,
                "outward": good / max(total, 1), "points_written": total, "report": _slim(report),
                "progress_tail": lines[-3:]}
    raise ValueError(spec["mode"])


def _slim(report):
    keep = ("points", "tiles", "tile_size", "halo", "spacing", "edges", "edge_agreement", "worker_peak_rss",
            "timings", "points_per_second", "signs")
    out = {k: report[k] for k in keep}
    out["groups"] = [{k: g[k] for k in ("rule", "flipped") if k in g} | {"tiles": len(g["tiles"])} for g in report["groups"]]
    out["max_core"] = max(report["core_points"])
    out["max_tile_points"] = max(c + h for c, h in zip(report["core_points"], report["halo_points"]))
    out["sample"] = report.get("sample")
    return out


def run_child(spec, timeout):
    code = f"import sys, json; sys.path.insert(0, {str(common.BENCH)!r}); import tiled; " \
           "print('@@RESULT@@' + json.dumps(tiled.child(json.loads(sys.argv[1])), default=float))"
    try:
        proc = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s"}
    marker = proc.stdout.rfind("@@RESULT@@")
    if marker < 0:
        tail = [line for line in (proc.stderr or "").strip().splitlines() if "PROFILE" not in line][-4:]
        return {"error": f"child exited with {proc.returncode}: " + " | ".join(tail)}
    return json.loads(proc.stdout[marker + len("@@RESULT@@"):].strip())


# --------------------------------------------------------------------------------------------
# Measurements


def agreement_of(a_path, b_path):
    a, b = np.load(a_path, mmap_mode="r"), np.load(b_path, mmap_mode="r")
    agree = 0
    for s in range(0, len(a), 1_000_000):
        agree += int(np.sum(np.einsum("ij,ij->i", a[s:s + 1_000_000], b[s:s + 1_000_000]) > 0))
    return agree / len(a)


def single(shape, n, timeout):
    pts, nrm = cached(shape, n)
    save = common.CACHE / f"tiled-single-{shape}-n{n}.npy"
    result = run_child({"mode": "single", "points": str(pts), "normals": str(nrm), "save": str(save)}, timeout)
    return result, save


def tiled(shape, n, tile_size, halo_spacings, timeout, flip=False):
    pts, nrm = cached(shape, n)
    save = common.CACHE / f"tiled-tiled-{shape}-n{n}-t{tile_size}-h{halo_spacings}{'-flip' if flip else ''}.npy"
    result = run_child({"mode": "tiled", "points": str(pts), "normals": str(nrm), "save": str(save),
                        "tile_size": tile_size, "halo_spacings": halo_spacings, "flip": flip}, timeout)
    return result, save


def load_rows():
    path = common.RESULTS / f"{NAME}.json"
    if path.exists():
        return json.loads(path.read_text()).get("rows", [])
    return []


def merge(rows, row):
    key = {k: row.get(k) for k in ("kind", "shape", "n", "tile_size", "halo_spacings")}
    rows = [r for r in rows if {k: r.get(k) for k in key} != key]
    rows.append(row)
    return rows


def save_row(row, env):
    """Merge `row` into the rows on disk (re-read, so that runs side by side keep each other's)."""
    rows = merge(load_rows(), row)
    common.write_result(NAME, "(partial: `python bench/tiled.py --publish-only` writes the tables)",
                        {"environment": env, "rows": rows})
    return rows


def mib(x):
    return "—" if x is None else f"{x:.0f} MiB"


def tables(rows):
    out = []
    agree = [r for r in rows if r["kind"] == "agreement"]
    if agree:
        body = []
        for r in sorted(agree, key=lambda r: (r["shape"], r["n"], r["tile_size"], r["halo_spacings"])):
            s, t = r["single"], r["tiled"]
            if "error" in t or "error" in s:
                body.append([fmt_count(r["n"]), r["shape"], fmt_count(r["tile_size"]), str(r["halo_spacings"]),
                             s.get("error", "ok"), t.get("error", "ok")] + ["—"] * 6)
                continue
            rep = t["report"]
            body.append([fmt_count(r["n"]), r["shape"], fmt_count(r["tile_size"]), str(r["halo_spacings"]),
                         str(rep["tiles"]), fmt(r["agreement"], 5), fmt(s["outward"], 5), fmt(t["outward"], 5),
                         fmt_seconds(s["seconds"]), fmt_seconds(t["seconds"]), mib(s["peak_rss_mib"]),
                         fmt(rep["edge_agreement"], 4)])
        out.append(common.md_table(
            ["points", "shape", "tile size", "halo (spacings)", "tiles", "agreement with one machine",
             "outward, one machine", "outward, tiled", "time, one machine", "time, tiled",
             "peak RSS, one machine", "halo agreement after reconciliation"], body))
    memory = [r for r in rows if r["kind"] == "memory"]
    if memory:
        body = []
        for r in sorted(memory, key=lambda r: (r["tile_size"], r["n"])):
            t = r["tiled"]
            if "error" in t:
                body.append([fmt_count(r["tile_size"]), fmt_count(r["n"]), t["error"], "—", "—", "—"])
                continue
            rep = t["report"]
            body.append([fmt_count(r["tile_size"]), fmt_count(r["n"]), str(rep["tiles"]), fmt_count(rep["max_tile_points"]),
                         mib(rep["worker_peak_rss"] / 2**20),
                         f"{rep['worker_peak_rss'] / rep['max_tile_points']:.0f} B", mib(t["peak_rss_mib"])])
        out.append(common.md_table(["tile size", "points", "tiles", "largest tile with halo",
                                    "peak RSS, largest worker", "per point of the largest tile",
                                    "peak RSS, client (holds the array)"], body))
    flips = [r for r in rows if r["kind"] == "flip"]
    if flips:
        body = []
        for r in sorted(flips, key=lambda r: (r["shape"], r["n"], r["halo_spacings"])):
            t = r["tiled"]
            if "error" in t:
                body.append([fmt_count(r["n"]), r["shape"], str(r["halo_spacings"]), t["error"], "—", "—", "—"])
                continue
            rep = t["report"]
            body.append([fmt_count(r["n"]), r["shape"], str(r["halo_spacings"]), str(rep["tiles"]),
                         f"{sum(1 for x in rep['signs'] if x < 0)} of {rep['tiles'] // 2}",
                         fmt(rep["edge_agreement"], 4), fmt(r.get("agreement"), 5)])
        out.append(common.md_table(["points", "shape", "halo (spacings)", "tiles", "flipped back (of flipped)",
                                    "halo agreement after reconciliation", "agreement with one machine"], body))
    big = [r for r in rows if r["kind"] == "big"]
    if big:
        body = []
        for r in big:
            t = r["result"]
            if "error" in t:
                tail = "; ".join(t.get("progress_tail", []))
                body.append([fmt_count(r["n"]), str(r["files"]), "—", t["error"] + (f" (last: {tail})" if tail else "")]
                            + ["—"] * 4)
                continue
            rep = t["report"]
            body.append([fmt_count(r["n"]), str(r["files"]), str(rep["tiles"]), fmt_seconds(t["seconds"]),
                         f"{t['peak_tree_rss_mib'] / 1024:.1f} GiB", mib(rep["worker_peak_rss"] / 2**20),
                         fmt(t["outward"], 5), f"{rep['points_per_second'] / 1e3:.0f}k"])
        out.append(common.md_table(["points", "LAZ files", "tiles", "wall time (read, orient, write)",
                                    "peak RSS, all processes", "peak RSS, largest worker", "outward",
                                    "points/s"], body))
    return out


def publish(rows, env):
    legend = ("`dipole_rs.distributed.orient_tiled` on a default local Dask cluster (2 worker processes, one "
              "thread each, on this 2-core machine) against `dipole_rs.orient` in one process, both with the "
              "library's defaults (network on). Agreement: share of points whose normals have the same sign on both "
              "paths. Peak RSS: `VmHWM` of the process (the tiled path: its largest worker; the client also holds "
              "the input array). Clouds: bumpy-cube samples with 0.03% noise (as bench/scaling.py), a synthetic "
              "terrain (height field, 4 points/m², 2 cm noise) and a room scanned from inside (`captures."
              "terrestrial_scan` of `captures.room_scene`, in the scanner's coordinates, its rows shuffled: "
              "outward there means facing the scanner, and no hint is given; the tiled path finds the scan through "
              "its global sample's capture cones). The big run reads LAZ tiles of terrain and writes "
              "oriented LAZ tiles (generation not timed); its peak RSS is the sum over the process tree, sampled "
              "every 0.5 s. Halo widths are in point spacings (the default is 16). The flipped-tiles table: every "
              "other tile is made to come back with its sign flipped (in-process workers), so only the halo "
              "reconciliation can put it right. The machine was shared with other jobs during these runs (load "
              "average 2-8 on 2 cores), so times are inflated, the single-process ones included (bench/scaling.py "
              "measured 74 s for the 10M bumpy cube on a quiet machine, 260 s here).")
    parts = tables(rows)
    md = "\n\n".join(["# Tiled orientation on Dask", f"_{common.environment_line(env)}_", legend] + parts)
    raw = {"environment": env, "rows": rows}
    common.publish(NAME, md, "\n\n".join(parts + [legend + " Raw numbers: `bench/results/tiled.*`; "
                                                  "`python bench/tiled.py --help`."]), raw)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="", help="comma-separated point counts for the agreement runs")
    ap.add_argument("--shapes", default="bumpy-cube,terrain")
    ap.add_argument("--tile-size", type=int, default=1_500_000)
    ap.add_argument("--halos", default="", help="halo widths (spacings) to sweep at the smallest size")
    ap.add_argument("--memory-tiles", default="", help="tile sizes for the worker-memory runs (terrain, at --sizes)")
    ap.add_argument("--flip-halos", default="", help="halo widths (spacings) of the flipped-tiles runs")
    ap.add_argument("--flip-size", type=int, default=1_000_000, help="points of the flipped-tiles runs")
    ap.add_argument("--flip-tile", type=int, default=125_000, help="tile size of the flipped-tiles runs")
    ap.add_argument("--memory-sizes", default="", help="point counts of the worker-memory runs (default: --sizes)")
    ap.add_argument("--big", type=int, default=0, help="points of the LAZ-tile run (0: none)")
    ap.add_argument("--big-tiles", type=int, default=100, help="LAZ files of the big run")
    ap.add_argument("--generate-only", action="store_true", help="only write the big run's LAZ tiles")
    ap.add_argument("--publish-only", action="store_true")
    ap.add_argument("--timeout", type=float, default=3600)
    args = ap.parse_args(argv)
    args.sizes = [int(float(s)) for s in args.sizes.split(",") if s]
    args.shapes = [s for s in args.shapes.split(",") if s]
    args.halos = [float(h) for h in args.halos.split(",") if h]
    args.memory_tiles = [int(float(s)) for s in args.memory_tiles.split(",") if s]
    args.flip_halos = [float(h) for h in args.flip_halos.split(",") if h]
    args.memory_sizes = [int(float(s)) for s in args.memory_sizes.split(",") if s]
    return args


def main(argv=None):
    args = parse_args(argv)
    env = common.environment()
    rows = load_rows()
    if args.publish_only:
        publish(rows, env)
        return
    from dipole_rs import distributed

    default_halo = distributed.HALO_SPACINGS
    for shape in args.shapes:
        for n in args.sizes:
            s, s_path = single(shape, n, args.timeout)
            halos = [default_halo] + ([h for h in args.halos if h != default_halo] if n == min(args.sizes) else [])
            for h in halos:
                t, t_path = tiled(shape, n, args.tile_size, h, args.timeout)
                row = {"kind": "agreement", "shape": shape, "n": n, "tile_size": args.tile_size, "halo_spacings": h,
                       "single": s, "tiled": t}
                if "error" not in s and "error" not in t:
                    row["agreement"] = agreement_of(s_path, t_path)
                print(f"{shape} {fmt_count(n)} halo {h}: agreement {row.get('agreement')} single {s.get('outward')} "
                      f"tiled {t.get('outward')} ({t.get('error', '')})", flush=True)
                rows = save_row(row, env)
    for tile_size in args.memory_tiles:
        for n in args.memory_sizes or args.sizes:
            t, _ = tiled("terrain", n, tile_size, default_halo, args.timeout)
            rows = save_row({"kind": "memory", "shape": "terrain", "n": n, "tile_size": tile_size,
                             "halo_spacings": default_halo, "tiled": t}, env)
            print(f"memory tile {tile_size} n {n}: worker peak "
                  f"{t.get('report', {}).get('worker_peak_rss', 0) / 2**20:.0f} MiB", flush=True)
    for shape in args.shapes if args.flip_halos else []:
        s, s_path = single(shape, args.flip_size, args.timeout)
        for h in args.flip_halos:
            t, t_path = tiled(shape, args.flip_size, args.flip_tile, h, args.timeout, flip=True)
            row = {"kind": "flip", "shape": shape, "n": args.flip_size, "tile_size": args.flip_tile, "halo_spacings": h,
                   "single": s, "tiled": t}
            if "error" not in s and "error" not in t:
                row["agreement"] = agreement_of(s_path, t_path)
            print(f"flip {shape} halo {h}: agreement {row.get('agreement')} {t.get('error', '')}", flush=True)
            rows = save_row(row, env)
    if args.big:
        folder = laz_tiles(args.big, args.big_tiles)
        if args.generate_only:
            return
        out_dir = common.CACHE / f"tiled-laz-out-n{args.big}"
        if out_dir.exists():
            import shutil

            shutil.rmtree(out_dir)
        log = common.CACHE / f"tiled-big-n{args.big}.log"
        log.unlink(missing_ok=True)
        print(f"big run: progress in {log}", flush=True)
        result = run_child({"mode": "big", "folder": str(folder), "out_dir": str(out_dir), "log": str(log),
                            "tile_size": distributed.DEFAULT_TILE_POINTS}, args.timeout)
        if "error" in result and log.exists():
            result["progress_tail"] = log.read_text().splitlines()[-3:]
        files = len(list(folder.glob("*.laz")))
        rows = save_row({"kind": "big", "shape": "terrain", "n": args.big, "tile_size": distributed.DEFAULT_TILE_POINTS,
                         "halo_spacings": default_halo, "files": files, "result": result}, env)
        print(f"big {fmt_count(args.big)}: {result}", flush=True)
    publish(load_rows(), env)


if __name__ == "__main__":
    main()
