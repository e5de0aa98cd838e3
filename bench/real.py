"""Real and simulated captures: dipole-rs with and without the sensor's hint, CloudCompare's MST
and Open3D, in the same run; then a stage-by-stage diagnosis of dipole-rs without hints.

    python bench/real.py            # the three captures of data/real + 7 simulated ones
    python bench/real.py --quick    # the crops of data/real + small simulated ones (smoke run)

Scoring follows data/real/README.md (`dipole_rs.captures.judged_score`): aerial captures are
judged on points whose reference normal is within 45 degrees of vertical (truth: facing +z),
RGB-D frames and the terrestrial scans (a room, a street) on points at most 70 degrees off the
view ray (truth: facing the sensor). The
reference normals that choose the judged points are the same for every method: PCA normals of
30 neighbours on real captures, the true normals on simulated ones (which are also scored
against the truth on every non-outlier point, column `truth`).

Writes bench/results/real.md and real.json and the README section bench:real.
"""

from __future__ import annotations

import argparse
import inspect
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import REPO, environment, environment_line, fmt, fmt_seconds, md_table, open3d_orient, publish  # noqa: E402

import dipole_rs  # noqa: E402
from dipole_rs import _core, captures  # noqa: E402
from dipole_rs.io import read_point_cloud  # noqa: E402
from dipole_rs.sensor import estimate_viewpoint, scanline_normals, viewpoints_from_scanlines  # noqa: E402

REAL = REPO / "data" / "real"
CC_MST_NEIGHBOURS = 12


# --------------------------------------------------------------------------------------------
# Captures


def real_capture(stem):
    """A capture of data/real: points, kind, sensor (PCD VIEWPOINT) and LAS scan records."""
    path = next(p for p in sorted(REAL.glob(stem + ".*")) if p.suffix in (".las", ".laz", ".pcd"))
    cloud = read_point_cloud(path)
    points = np.asarray(cloud.points, dtype=np.float64)
    finite = np.all(np.isfinite(points), axis=1)
    points = points[finite]
    entry = dict(name=path.name, source="real", points=points, truth=None, outlier=None)
    if path.suffix in (".las", ".laz"):
        props = cloud.properties
        entry.update(kind="aerial", sensor=None,
                     records={k: np.asarray(props[k])[finite] for k in ("gps_time", "scan_angle_rank", "scan_direction_flag")
                              if k in props})
    else:
        viewpoint = getattr(cloud, "viewpoint", None)
        entry.update(kind="rgbd", sensor=np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)[:3],
                     records=None)
    entry["reference"] = _core.estimate_normals(points, 30, "pca")
    return entry


def simulated_captures(quick):
    """2-3 depth frames of different table-top scenes, a terrestrial scan of a room, a rotating
    LiDAR's frame of a street and 2 airborne strips."""
    out = []
    frames = [("sim frame A: spot, bumpy-cube, fandisk, cow", ("spot", "bumpy-cube", "fandisk", "cow"), 0),
              ("sim frame B: homer, cheburashka, arm", ("homer", "cheburashka", "arm"), 1),
              ("sim frame C: 3holes, knight, screwdriver, spot, cow", ("3holes", "decimated-knight", "screwdriver", "spot", "cow"), 2)]
    for label, objects, seed in frames[:1] if quick else frames:
        scene = captures.tabletop_scene(objects=objects, seed=seed, mesh_dir=REPO / "data" / "meshes")
        camera = scene.camera(width=160, height=120, focal=131.25) if quick else scene.camera(azimuth_deg=-90 + 25 * (seed - 1))
        cap = captures.depth_frame(scene, camera, seed=seed)
        out.append(dict(name=label, source="simulated", kind="rgbd", points=cap.points, sensor=cap.sensor,
                        truth=cap.normals, outlier=cap.outlier, reference=cap.normals, records=None))
    # A terrestrial scan from inside a furnished room, in the scanner's coordinates (closed:
    # without its sensor the room's surfaces would face away from it).
    room = captures.terrestrial_scan(captures.room_scene(seed=20), (0.3, -0.2, 1.5), step_deg=1.2 if quick else 0.4, seed=20)
    out.append(dict(name="sim room scan, scanner coordinates", source="simulated", kind="rgbd", points=room.points,
                    sensor=room.sensor, truth=room.normals, outlier=room.outlier, reference=room.normals, records=None,
                    panorama=True))
    # A rotating LiDAR's frame of a street (40 degrees of elevation, open, no height field: the
    # facades hold much of it), in the sensor's coordinates.
    street = captures.terrestrial_scan(captures.street_scene(seed=21), (0.0, 0.0, 1.8), step_deg=1.0 if quick else 0.25,
                                       elevation_deg=(-25.0, 15.0), range_noise=0.02, seed=21)
    out.append(dict(name="sim street, rotating LiDAR, sensor coordinates", source="simulated", kind="rgbd",
                    points=street.points, sensor=street.sensor, truth=street.normals, outlier=street.outlier,
                    reference=street.normals, records=None, panorama=True))
    strips = [("sim strip, scanlines 2x denser along track", 2.0, 10), ("sim strip, scanlines 5x denser along track", 5.0, 11)]
    for label, anisotropy, seed in strips:
        scene = captures.airborne_scene(seed=seed, size=(60.0, 40.0) if quick else (160.0, 100.0),
                                        n_buildings=3 if quick else 8, n_trees=8 if quick else 40)
        cap = captures.airborne_scan(scene, seed=seed, altitude=60.0 if quick else 140.0, anisotropy=anisotropy)
        out.append(dict(name=label, source="simulated", kind="aerial", points=cap.points, sensor=cap.sensor,
                        truth=cap.normals, outlier=cap.outlier, reference=cap.normals,
                        records=dict(gps_time=cap.gps_time, scan_angle_rank=np.round(cap.scan_angle),
                                     scan_direction_flag=cap.scan_direction)))
    return out


# --------------------------------------------------------------------------------------------
# Methods


def orient_has_hints():
    params = inspect.signature(dipole_rs.orient).parameters
    return "viewpoint" in params and "up" in params


def hint_of(entry):
    """The capture's own hint: its viewpoint (RGB-D) or up = +z (aerial)."""
    return {"up": (0.0, 0.0, 1.0)} if entry["kind"] == "aerial" else {"viewpoint": entry["sensor"]}


def recovered_hint(entry):
    """A hint recovered from the data alone: the frame's estimated camera centre, or the
    aircraft positions from the LAS scan records."""
    if entry.get("panorama"):  # a camera-centre fit assumes one field of view
        return None
    if entry["kind"] == "rgbd":
        return {"viewpoint": estimate_viewpoint(entry["points"], entry["reference_pca"])}
    rec = entry["records"]
    if not rec or not all(k in rec for k in ("gps_time", "scan_angle_rank", "scan_direction_flag")):
        return None
    return {"viewpoint": viewpoints_from_scanlines(entry["points"], rec["gps_time"], rec["scan_angle_rank"],
                                                   rec["scan_direction_flag"])}


def cloudcompare_binary():
    return shutil.which("CloudCompare") or shutil.which("cloudcompare")


def cloudcompare_orient(points, neighbours=CC_MST_NEIGHBOURS, timeout=900):
    """CloudCompare's octree normals + MST orientation, headless. Returns (normals, seconds):
    the time is the whole process (start-up and text I/O included: CloudCompare has no API).
    Coordinates are centred first (no global shift); the output keeps the input order, which
    is checked point by point."""
    binary = cloudcompare_binary()
    centre = points.mean(axis=0)
    local = points - centre
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.xyz", Path(tmp) / "out.asc"
        np.savetxt(src, local, fmt="%.6f")
        cmd = [binary, "-SILENT", "-AUTO_SAVE", "OFF", "-O", str(src), "-OCTREE_NORMALS", "AUTO",
               "-ORIENT_NORMS_MST", str(neighbours), "-C_EXPORT_FMT", "ASC", "-ADD_HEADER", "-SAVE_CLOUDS", "FILE", str(dst)]
        env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
        t0 = time.perf_counter()
        run = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
        seconds = time.perf_counter() - t0
        if run.returncode != 0 or not dst.exists():
            raise RuntimeError(f"CloudCompare failed (status {run.returncode}): {run.stdout[-300:]} {run.stderr[-300:]}")
        data = np.loadtxt(dst, comments="//")
    if data.shape != (len(points), 6):
        raise RuntimeError(f"CloudCompare wrote {data.shape} values for {len(points)} points")
    if np.abs(data[:, :3] - local).max() > 1e-4 * max(1.0, np.abs(local).max()):
        raise RuntimeError("CloudCompare changed the point order")
    return data[:, 3:6], seconds


# --------------------------------------------------------------------------------------------
# Stage-by-stage diagnosis (dipole-rs without hints, as pipeline._orient_all runs it)


def _patch_scores(normals, implied, judged, labels):
    """Share of judged points facing the implied side; how much of the error is inside patches
    (minority points of a patch) and how much is whole patches with the wrong sign."""
    agree = np.einsum("ij,ij->i", normals, implied) > 0
    lab, ag = labels[judged], agree[judged]
    n_patches = int(labels.max()) + 1
    count = np.bincount(lab, minlength=n_patches)
    right = np.bincount(lab, weights=ag, minlength=n_patches)
    wrong_major = (count > 0) & (right < count / 2)
    return dict(outward=float(ag.mean()),
                inside_patches=float(np.minimum(right, count - right).sum() / judged.sum()),
                wrong_patches=int(wrong_major.sum()), patches=int((count > 0).sum()),
                points_in_wrong_patches=float(count[wrong_major].sum() / judged.sum()))


def stage_diagnosis(entry, normals=None, tag="default"):
    """Score every stage of the no-hint pipeline on the capture's judged points."""
    from dipole_rs.network import coherent_patches

    points = entry["points"]
    reps = np.arange(len(points)) if len(points) <= 100_000 else _core.representatives(points, 100_000)
    p = points[reps]
    k = dipole_rs.auto_k(points)
    sensor = entry["sensor"]
    if sensor is not None and np.ndim(sensor) == 2:
        sensor = sensor[reps]
    judged, implied = captures.judged_mask(entry["reference"][reps], p, entry["kind"], sensor)
    prep = _core.prepare(p, None if normals is None else normals[reps], k=k, method="jet", grid=0,
                         min_patch_size=15, patch_size=30)
    labels = prep.labels
    row = dict(capture=entry["name"], variant=tag, k=k)
    if entry["truth"] is not None:
        cos = np.abs(np.einsum("ij,ij->i", prep.normals, entry["truth"][reps]))
        row["normals_off_30deg"] = float(np.mean(cos[~entry["outlier"][reps]] < np.cos(np.radians(30))))
    coherent, confidence = coherent_patches(prep.points, prep.normals, labels, prep.planar, k=prep.k)
    row["coherence"] = _patch_scores(coherent, implied, judged, labels)
    for stage, kwargs in (("propagation", dict(diffusion_passes=0, nesting_band=(-1e9, 1e9))),
                          ("+ diffusion", dict(diffusion_passes=1, nesting_band=(-1e9, 1e9))),
                          ("+ nesting (full)", dict(diffusion_passes=1))):
        result = prep.propagate(coherent, confidence, softening=prep.spacing, **kwargs)
        s = _patch_scores(result["normals"], implied, judged, labels)
        s.update(global_flip=bool(result["global_flip"]), mean_winding=float(result["mean_winding"]),
                 diffusion_flips=int(result["diffusion_flips"]), nesting_flips=int(result["nesting_flips"]))
        row[stage] = s
    return row


# --------------------------------------------------------------------------------------------


def score(entry, normals):
    s = captures.judged_score(normals, entry["reference"], entry["sensor"], entry["points"], entry["kind"])
    if entry["truth"] is not None:
        keep = ~entry["outlier"]
        s["truth"] = float(np.mean(np.einsum("ij,ij->i", normals[keep], entry["truth"][keep]) > 0))
    return s


def run(quick, open3d_k, skip_open3d, skip_cc, diagnose):
    names = ["autzen_crop", "table_crop", "milk_crop"] if quick else ["autzen", "table", "milk"]
    entries = [real_capture(n) for n in names] + simulated_captures(quick)
    hints = orient_has_hints()
    cc = None if skip_cc else cloudcompare_binary()
    # One small call first: the ensemble's sessions load once per process (about 0.1-0.2 s),
    # which would otherwise fall on whichever capture comes first.
    dipole_rs.orient(entries[0]["points"][:5000])
    rows = []
    for entry in entries:
        points = entry["points"]
        entry["reference_pca"] = entry["reference"] if entry["source"] == "real" else _core.estimate_normals(points, 30, "pca")
        r = dict(capture=entry["name"], source=entry["source"], kind=entry["kind"], points=len(points))
        t0 = time.perf_counter()
        detailed = dipole_rs.orient_detailed(points)
        r["dipole_time"] = time.perf_counter() - t0
        default = np.asarray(detailed.normals, dtype=np.float64)
        # the hint the geometry implied (hints.implied), and the probe stage that found it
        r["implied_hint"] = next(iter(detailed.stats.get("implied_hint", {})), None)
        r["probe_time"] = detailed.timings.get("probe")
        r["dipole"] = score(entry, default)
        r["judged"] = r["dipole"]["judged"]
        if hints:
            t0 = time.perf_counter()
            hinted = np.asarray(dipole_rs.orient(points, **hint_of(entry)), dtype=np.float64)
            r["hint_time"] = time.perf_counter() - t0
            r["hint"] = score(entry, hinted)
            r["hint_kind"] = "up=+z" if entry["kind"] == "aerial" else "viewpoint"
            t0 = time.perf_counter()
            recovered = recovered_hint(entry)
            if recovered is not None:
                oriented = np.asarray(dipole_rs.orient(points, **recovered), dtype=np.float64)
                r["recovered_time"] = time.perf_counter() - t0
                r["recovered"] = score(entry, oriented)
                if entry["kind"] == "rgbd" and entry["sensor"] is not None:
                    r["viewpoint_error"] = float(np.linalg.norm(recovered["viewpoint"] - entry["sensor"]))
                    r["viewpoint_distance"] = float(np.linalg.norm(points - entry["sensor"], axis=1).mean())
        if cc:
            try:
                normals, seconds = cloudcompare_orient(points)
                r["cc"], r["cc_time"] = score(entry, normals), seconds
            except (RuntimeError, subprocess.TimeoutExpired) as exc:
                r["cc_error"] = str(exc)[:200]
        if not skip_open3d:
            t0 = time.perf_counter()
            normals = open3d_orient(points, k=open3d_k)
            r["o3d_time"] = time.perf_counter() - t0
            r["o3d"] = score(entry, normals)
        rows.append(r)
        print(f"{entry['name']}: {len(points)} points, dipole-rs {r['dipole']['outward']:.4f} ({r['dipole_time']:.2f} s)"
              + (f", hint {r['hint']['outward']:.4f}" if "hint" in r else "")
              + (f", CC {r['cc']['sign_free']:.4f} ({r['cc_time']:.2f} s)" if "cc" in r else "")
              + (f", Open3D {r['o3d']['sign_free']:.4f} ({r['o3d_time']:.2f} s)" if "o3d" in r else ""), flush=True)
    stages = []
    if diagnose:
        for entry in entries:
            stages.append(stage_diagnosis(entry))
            if entry["kind"] == "aerial":
                stages.append(stage_diagnosis(entry, normals=scanline_normals(entry["points"]), tag="scanline_normals"))
            print(f"stages: {entry['name']} done", flush=True)
    return rows, stages, dict(hints=hints, cloudcompare=cc, open3d_k=open3d_k)


def render(rows, stages, setup, info, quick):
    def pct(s, key="outward"):
        return fmt(s[key], 4) if s else "—"

    headers = ["capture", "points", "judged", "dipole-rs with hint", "time", "dipole-rs no hint", "sign-free", "time",
               "dipole-rs recovered sensor", "CloudCompare MST sign-free", "time", "Open3D sign-free", "time",
               "dipole-rs (no hint) / Open3D time", "dipole-rs (no hint) / CloudCompare time"]
    table = []
    for r in rows:
        truth = r["dipole"].get("truth")
        table.append([
            r["capture"], f"{r['points']:,}", f"{r['judged']:,}",
            (pct(r.get("hint")) + f" ({r['hint_kind']})") if "hint" in r else "not run",
            fmt_seconds(r["hint_time"]) if "hint_time" in r else "—",
            pct(r["dipole"]) + (f" (truth {truth:.4f})" if truth is not None else "")
            + (f" (implied {r['implied_hint']})" if r.get("implied_hint") else ""),
            pct(r["dipole"], "sign_free"), fmt_seconds(r["dipole_time"]),
            pct(r.get("recovered")) if "recovered" in r else "—",
            pct(r.get("cc"), "sign_free") if "cc" in r else r.get("cc_error", "not run")[:40],
            fmt_seconds(r["cc_time"]) if "cc_time" in r else "—",
            pct(r.get("o3d"), "sign_free") if "o3d" in r else "not run",
            fmt_seconds(r["o3d_time"]) if "o3d_time" in r else "—",
            f"{r['dipole_time'] / r['o3d_time']:.2f}×" if "o3d_time" in r else "—",
            f"{r['dipole_time'] / r['cc_time']:.2f}×" if "cc_time" in r else "—",
        ])
    main = md_table(headers, table, align=["l"] + ["r"] * (len(headers) - 1))
    note = (
        f"{'Quick run (crops, small simulated captures). ' if quick else ''}"
        "Judged as data/real/README.md says: aerial points whose reference normal is within 45° of vertical must face +z, "
        "RGB-D points (and the terrestrial scans') at most 70° off the view ray must face the camera (the scanner; "
        "reference normals: PCA of 30 neighbours on real "
        "captures, the truth on simulated ones; the same judged points for every method). `truth`: simulated captures "
        "scored against the true normals on every non-outlier point. Hint: `orient(points, viewpoint=PCD VIEWPOINT / "
        "simulated camera)` for RGB-D, `orient(points, up=(0, 0, 1))` for aerial. Recovered sensor: "
        "`orient(points, viewpoint=...)` with the camera centre estimated from the frame (not for the room and street scans: "
        "the fit assumes one field of view) by "
        "`dipole_rs.sensor.estimate_viewpoint`, or the aircraft positions recovered from GPS time, scan angle and scan "
        "direction by `dipole_rs.sensor.viewpoints_from_scanlines` (time includes the estimate). "
        "No hint: `implied` names the hint the geometry implied (`hints.scanned_from_origin`: a scan from inside in its "
        "scanner's coordinates; `hints.implied`: origin or fitted camera centre = viewpoint, height field = up). "
        f"CloudCompare: `-OCTREE_NORMALS AUTO -ORIENT_NORMS_MST {CC_MST_NEIGHBOURS}` headless, its time is the whole "
        "process (start-up and text I/O included); its MST is not deterministic: the same input scored 0.54-0.96 "
        "(sim frame A) and 0.93-0.99 (milk) over four runs of this bench. Open3D: `estimate_normals` + `orient_normals_consistent_tangent_plane`"
        f" with k = {setup['open3d_k']}. Both cannot know the side, so they are given their sign-free score. "
        "Wall clock, one run each, in one process, after one warm-up call of dipole-rs (the network's "
        "sessions load once per process)."
    )
    parts = ["# Real captures\n", environment_line(info) + "\n", main, "", note, ""]
    if stages:
        s_headers = ["capture", "variant", "k", "normals > 30° off", "after coherence", "propagation", "wrong patches",
                     "+ diffusion", "+ nesting (full)", "nesting flips", "global flip", "mean winding"]
        s_rows = []
        for s in stages:
            prop, diff, full = s["propagation"], s["+ diffusion"], s["+ nesting (full)"]
            s_rows.append([
                s["capture"], s["variant"], s["k"], fmt(s["normals_off_30deg"], 3) if "normals_off_30deg" in s else "—",
                f"{s['coherence']['inside_patches']:.3f} inside patches",
                f"{prop['outward']:.4f} (sign-free {max(prop['outward'], 1 - prop['outward']):.4f})",
                f"{prop['wrong_patches']} of {prop['patches']} ({prop['points_in_wrong_patches']:.3f} of points)",
                f"{diff['outward']:.4f}", f"{full['outward']:.4f}", f"{full['nesting_flips']:,}",
                str(full["global_flip"]), f"{full['mean_winding']:.3f}"])
        parts += ["## Stage by stage (dipole-rs, no hint)\n",
                  md_table(s_headers, s_rows, align=["l", "l"] + ["r"] * (len(s_headers) - 2)), "",
                  "The core's stages as `pipeline._orient_all` chains them (`_core.prepare`, the network's `coherent_patches`, "
                  "`_core.propagate`), on at most 100k representatives, without the prior that `orient` now adds on "
                  "open clouds (`hints.implied`: a frame in sensor coordinates faces the origin, a height field +z, a frame "
                  "in world coordinates its fitted camera centre), "
                  "scored on the judged points: "
                  "`normals > 30° off`: unoriented normals more than 30° from the truth (simulated only); "
                  "`inside patches`: judged points that disagree with their patch's majority (the coherence step's "
                  "errors, which no patch sign can fix); `propagation`: outward share after propagation and the global "
                  "sign, diffusion and nesting off; `wrong patches`: patches whose majority faces the wrong side "
                  "(propagation / global-sign errors); then diffusion on, then the nesting pass (the default pipeline). "
                  "`scanline_normals`: the same pipeline given `dipole_rs.sensor.scanline_normals` (PCA normals whose "
                  "neighbourhood is widened from 20 to 80 neighbours where the 20 nearest are nearly collinear, i.e. lie "
                  "on one scanline).", ""]
    full_md = "\n".join(parts)
    readme = "\n".join([main, "", note + " Stage-by-stage diagnosis and the environment: `bench/results/real.md`."])
    return full_md, readme


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="crops and small simulated captures (smoke run)")
    parser.add_argument("--open3d-k", type=int, default=20, help="Open3D's neighbours (default 20)")
    parser.add_argument("--no-open3d", action="store_true")
    parser.add_argument("--no-cloudcompare", action="store_true")
    parser.add_argument("--no-stages", action="store_true", help="skip the stage-by-stage diagnosis")
    parser.add_argument("--render-only", action="store_true",
                        help="re-render bench/results/real.json into real.md and the README (no measuring)")
    parser.add_argument("--output", default="real", help="result name (bench/results/NAME.*); README only for 'real'; "
                        "--quick writes nothing and prints the tables")
    args = parser.parse_args(argv)
    if args.render_only:
        import json

        raw = json.loads((REPO / "bench" / "results" / "real.json").read_text())
        full_md, readme_md = render(raw["rows"], raw["stages"], raw["setup"], raw["environment"], raw["quick"])
        publish("real", full_md, readme_md, raw)
        return
    info = environment()
    rows, stages, setup = run(args.quick, args.open3d_k, args.no_open3d, args.no_cloudcompare, not args.no_stages)
    full_md, readme_md = render(rows, stages, setup, info, args.quick)
    raw = dict(environment=info, setup=setup, quick=args.quick, rows=rows, stages=stages)
    if args.quick:  # a smoke run publishes nothing
        print(full_md)
    elif args.output == "real":
        publish("real", full_md, readme_md, raw)
    else:
        from common import write_result

        print(f"wrote {write_result(args.output, full_md, raw).relative_to(REPO)} (README left alone)")


if __name__ == "__main__":
    main()
