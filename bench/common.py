"""Shared pieces of the benchmarks: clouds, the Open3D peer, timing, isolated runs with peak
RSS, markdown tables and README sections.

The benchmarks measure the working tree: ``<repo>/python`` is put first on ``sys.path`` so that
``import dipole_rs`` finds this checkout (and its ``models/``) even when an older, non-editable
copy is installed in site-packages. Set ``DIPOLE_BENCH_INSTALLED=1`` to benchmark the installed
package instead.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
MESH_DIR = REPO / "data" / "meshes"
RESULTS = BENCH / "results"
CACHE = BENCH / ".cache"
README = REPO / "README.md"

if os.environ.get("DIPOLE_BENCH_INSTALLED") != "1":
    _src = str(REPO / "python")
    if _src not in sys.path[:1]:
        sys.path.insert(0, _src)
if str(BENCH) not in sys.path:
    sys.path.insert(0, str(BENCH))

#: Meshes never used in training.
HELD_OUT = ("cow", "fandisk", "homer", "bumpy-cube")

#: condition -> (noise as a fraction of the bounding-box diagonal, density ratio)
CONDITIONS = {
    "clean": (0.0, 1.0),
    "noisy-0.3": (0.003, 10.0),
    "noisy-0.6": (0.006, 10.0),
}
#: Conditions for the thin shapes of `shapes.py` (uniform density: the thinness is the test).
THIN_CONDITIONS = {
    "thin": (0.0, 1.0),
    "thin-noisy": (0.003, 1.0),
}


# --------------------------------------------------------------------------------------------
# Clouds


def mesh_names():
    """Stems of every mesh in data/meshes, sorted."""
    return sorted(p.stem for p in MESH_DIR.iterdir() if p.suffix.lower() in (".obj", ".off", ".ply", ".stl"))


def mesh_path(name):
    for p in MESH_DIR.iterdir():
        if p.stem == name and p.suffix.lower() in (".obj", ".off", ".ply", ".stl"):
            return p
    raise FileNotFoundError(f"no mesh named {name!r} in {MESH_DIR} (have: {', '.join(mesh_names())})")


_MESHES = {}


def load_mesh(name):
    """A mesh of data/meshes by stem (cached), face normals outward where it is closed."""
    if name not in _MESHES:
        from dipole_rs.sampling import load_mesh as _load

        _MESHES[name] = _load(mesh_path(name))
    return _MESHES[name]


def stable_seed(*parts, base=0):
    """A seed that depends only on the given strings/numbers (not on Python's hash salt)."""
    key = "/".join(str(p) for p in parts).encode()
    return (zlib.crc32(key) + 1_000_003 * int(base)) % (2**32)


def cloud(mesh, n, noise, density_ratio, seed):
    """``(points float64, true_normals float64)`` sampled on ``mesh``."""
    from dipole_rs.sampling import sample_cloud

    return sample_cloud(mesh, n, noise=noise, density_ratio=density_ratio, seed=seed)


def sample_large(mesh, n, *, noise=0.0, seed=0, chunk=500_000):
    """Sample a big uniform cloud in chunks (bounded memory: ``sample_cloud`` draws twice the
    requested count at once). Points float64, normals float32."""
    from dipole_rs.sampling import sample_cloud

    points = np.empty((n, 3), dtype=np.float64)
    normals = np.empty((n, 3), dtype=np.float32)
    done, i = 0, 0
    while done < n:
        m = min(chunk, n - done)
        p, q = sample_cloud(mesh, m, noise=noise, density_ratio=1.0, seed=stable_seed("chunk", i, base=seed))
        points[done:done + m] = p
        normals[done:done + m] = q
        done += m
        i += 1
    return points, normals


def cached_arrays(stem, make):
    """Paths ``(STEM-points.npy, STEM-normals.npy)`` in the cache, made by ``make() -> (points,
    normals)`` on first use (each written to a temporary file, then renamed)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    pts, nrm = CACHE / f"{stem}-points.npy", CACHE / f"{stem}-normals.npy"
    if not (pts.exists() and nrm.exists()):
        for path, arr in zip((pts, nrm), make()):
            tmp = path.with_suffix(".tmp.npy")
            np.save(tmp, arr)
            tmp.replace(path)
    return pts, nrm


def cached_cloud(tag, mesh_name, n, *, noise=0.0, seed=0):
    """Paths ``(points.npy, normals.npy)`` of a cached large cloud, sampled on first use."""
    return cached_arrays(f"{tag}-{mesh_name}-n{n}-noise{noise:g}-seed{seed}",
                         lambda: sample_large(load_mesh(mesh_name), n, noise=noise, seed=seed))


# --------------------------------------------------------------------------------------------
# Scores and methods


def outward(normals, true_normals):
    """Share of points whose normal has a positive dot product with the truth."""
    from dipole_rs.sampling import outward_score

    return outward_score(normals, true_normals)


def sign_free(score):
    """Score that ignores a global flip: ``max(s, 1 - s)``."""
    return max(score, 1.0 - score)


def dipole_orient(points, *, network=False, **kwargs):
    import dipole_rs

    return dipole_rs.orient(points, network=network, **kwargs)


def network_unavailable_reason():
    """None when ``orient(network=True)`` works, else a one-line reason (e.g. no models).

    A cloud whose patches are all planar never loads the models, so the ensemble is also
    loaded directly, and the probe cloud is a noisy, curved one."""
    import dipole_rs

    try:
        from dipole_rs.network import PatchEnsemble
    except ImportError:
        PatchEnsemble = None
    try:
        if PatchEnsemble is not None:
            PatchEnsemble()
        p, _ = cloud(load_mesh("decimated-knight" if "decimated-knight" in mesh_names() else mesh_names()[0]),
                     3000, 0.003, 1.0, 0)
        dipole_rs.orient(p, network=True)
    except Exception as exc:  # noqa: BLE001 - any failure means "column unavailable"
        return f"{type(exc).__name__}: {exc}"
    return None


def component_labels(mesh, points):
    """Connected component (of the mesh's faces) of the face nearest to each point, via
    Open3D's raycasting scene; with ``counts`` of points per component."""
    import open3d as o3d
    import trimesh

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    hit = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
    face = hit["primitive_ids"].numpy().astype(np.int64)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    return np.asarray(labels)[face]


def component_scores(mesh, points, normals, true_normals, min_share=0.02):
    """Outward share per mesh component holding at least ``min_share`` of the points, largest
    first: list of ``{"component", "share", "outward"}``."""
    labels = component_labels(mesh, points)
    good = np.einsum("ij,ij->i", np.asarray(normals, float), np.asarray(true_normals, float)) > 0
    out = []
    ids, counts = np.unique(labels, return_counts=True)
    for c, count in sorted(zip(ids, counts), key=lambda t: -t[1]):
        if count / len(points) >= min_share:
            out.append({"component": int(c), "share": float(count / len(points)),
                        "outward": float(good[labels == c].mean())})
    return out


def open3d_orient(points, k=20, knn=None):
    """Open3D's peer: PCA normals of ``knn`` neighbours (default ``k``), then Hoppe's MST
    orientation with ``k`` neighbours. Returns the (n, 3) float64 normals. Open3D's own threading applies."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k if knn is None else knn))
    pc.orient_normals_consistent_tangent_plane(k)
    return np.asarray(pc.normals)


def timed(fn, *args, **kwargs):
    """``(result, seconds)`` of one call, wall clock."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


# --------------------------------------------------------------------------------------------
# Isolated runs: a fresh interpreter per measurement, peak RSS from the child itself


def _rss_now_kib():
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)
    except OSError:  # pragma: no cover - not Linux
        return float("nan")


def _peak_rss_kib():
    """Peak resident set of this process in KiB.

    ``VmHWM`` of /proc/self/status belongs to the address space, so it starts afresh at exec.
    ``ru_maxrss`` does not: Linux carries it over from the forking parent (a child of a 300 MiB
    parent reports at least 300 MiB), so it is only the fallback off Linux."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:  # pragma: no cover - not Linux
        pass
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak // 1024 if sys.platform == "darwin" else peak  # bytes on macOS, KiB on Linux


def _child_orient(method, points_path, normals_path, kwargs):
    """Run in a fresh interpreter: load the cloud, orient it, report time, peak RSS, scores."""
    if method == "dipole":
        import dipole_rs  # noqa: F401 - imported before the clock starts

        fn = lambda: dipole_orient(points, **kwargs)  # noqa: E731
    elif method == "open3d":
        import open3d  # noqa: F401

        fn = lambda: open3d_orient(points, **kwargs)  # noqa: E731
    else:
        raise ValueError(method)
    points = np.load(points_path)
    base_kib = _rss_now_kib()  # interpreter + library + input cloud
    normals, seconds = timed(fn)
    peak_kib = _peak_rss_kib()  # before the truth is loaded, so it is the method's peak
    del points
    truth = np.load(normals_path)
    score = outward(normals, truth)
    return {
        "seconds": seconds,
        "peak_rss_mib": peak_kib / 1024,
        "base_rss_mib": base_kib / 1024,
        "outward": score,
        "sign_free": sign_free(score),
    }


_CHILD_MAIN = r"""
import json, sys, traceback
sys.path.insert(0, {bench!r})
import common
args = json.loads(sys.argv[1])
try:
    out = common._child_orient(**args)
except BaseException as exc:
    traceback.print_exc()
    out = {{"error": f"{{type(exc).__name__}}: {{exc}}"}}
sys.stdout.write("\n@@RESULT@@" + json.dumps(out) + "\n")
"""


def run_isolated(method, points_path, normals_path, *, timeout=None, **kwargs):
    """Orient a cached cloud in a fresh Python process (``method`` is "dipole" or "open3d").

    Returns a dict with ``seconds`` (the method's wall time inside the child, excluding imports
    and loading), ``peak_rss_mib`` (the child's peak resident set, ``VmHWM``: interpreter,
    libraries, the input cloud and everything the method allocated), ``base_rss_mib`` (resident set after
    importing the library and loading the cloud, before the method), ``outward``, ``sign_free``; or ``error`` when the child fails,
    crashes, is killed (e.g. out of memory) or times out.
    """
    args = json.dumps({"method": method, "points_path": str(points_path),
                       "normals_path": str(normals_path), "kwargs": kwargs})
    code = _CHILD_MAIN.format(bench=str(BENCH))
    env = dict(os.environ)
    try:
        proc = subprocess.run([sys.executable, "-c", code, args], capture_output=True, text=True,
                              timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout} s"}
    marker = proc.stdout.rfind("@@RESULT@@")
    if marker < 0:
        tail = (proc.stderr or "").strip().splitlines()[-3:]
        return {"error": f"child exited with {proc.returncode}" + (": " + " | ".join(tail) if tail else "")}
    out = json.loads(proc.stdout[marker + len("@@RESULT@@"):].strip())
    if "error" in out and proc.stderr:
        sys.stderr.write(proc.stderr)
    return out


# --------------------------------------------------------------------------------------------
# Reporting


def environment():
    """A few facts about the machine and versions, for the header of each result file."""
    info = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }
    try:
        import dipole_rs

        info["dipole_rs"] = f"{getattr(dipole_rs, '__version__', '?')} ({Path(dipole_rs.__file__).parent})"
        import hashlib

        core = Path(dipole_rs._core.__file__)
        info["core_build"] = (f"{hashlib.sha1(core.read_bytes()).hexdigest()[:10]} "
                              f"built {time.strftime('%Y-%m-%d %H:%M', time.localtime(core.stat().st_mtime))}")
    except Exception as exc:  # noqa: BLE001
        info["dipole_rs"] = f"import failed: {exc}"
    try:
        import open3d

        info["open3d"] = open3d.__version__
    except Exception:  # noqa: BLE001
        info["open3d"] = None
    try:
        rev = subprocess.run(["git", "--no-optional-locks", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "--no-optional-locks", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        info["commit"] = rev.stdout.strip() + (" (modified tree)" if dirty.stdout.strip() else "")
    except Exception:  # noqa: BLE001
        info["commit"] = None
    return info


def environment_line(info):
    parts = [f"{info['date']}", f"commit {info.get('commit')}", f"dipole_rs {info.get('dipole_rs')}",
             f"core {info.get('core_build')}",
             f"Open3D {info.get('open3d')}", f"Python {info['python']}", f"{info['cpus']} CPUs",
             f"load average {info.get('load_average')}"]
    return "; ".join(str(p) for p in parts)


def fmt(x, digits=3, suffix=""):
    """A number for a table; None/NaN become an em dash."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "—"
    if isinstance(x, str):
        return x
    return f"{x:.{digits}f}{suffix}"


def fmt_seconds(s):
    if s is None or (isinstance(s, float) and not np.isfinite(s)):
        return "—"
    if s < 1:
        return f"{s * 1000:.0f} ms"
    if s < 100:
        return f"{s:.2f} s"
    return f"{s:.0f} s"


def fmt_count(n):
    n = int(n)
    for unit, div in (("M", 1_000_000), ("k", 1_000)):
        if n >= div and n % (div // 10 or 1) == 0:
            v = n / div
            return f"{v:g}{unit}"
    return str(n)


def md_table(headers, rows, align=None):
    """A GitHub markdown table. ``align``: one of "l", "r", "c" per column (default: first
    column left, others right)."""
    align = align or ["l"] + ["r"] * (len(headers) - 1)
    rule = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(str(h) for h in headers) + " |",
             "| " + " | ".join(rule[a] for a in align) + " |"]
    for row in rows:
        lines.append("| " + " | ".join(str(c).replace("|", "\\|").replace("\n", " ") for c in row) + " |")
    return "\n".join(lines)


def write_result(name, markdown, raw=None):
    """Write ``bench/results/NAME.md`` (and ``NAME.json`` with ``raw``); returns the md path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.md"
    path.write_text(markdown.rstrip() + "\n")
    if raw is not None:
        (RESULTS / f"{name}.json").write_text(json.dumps(raw, indent=2, default=_json_default) + "\n")
    return path


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(type(x))


def update_readme(name, markdown, readme=README):
    """Replace the text between ``<!-- bench:NAME:start -->`` and ``<!-- bench:NAME:end -->``
    in the README. Returns True when the markers were found; the README is left alone
    otherwise."""
    readme = Path(readme)
    if not readme.exists():
        return False
    text = readme.read_text()
    start, end = f"<!-- bench:{name}:start -->", f"<!-- bench:{name}:end -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.DOTALL)
    if not pattern.search(text):
        return False
    new = pattern.sub(lambda _: f"{start}\n{markdown.strip()}\n{end}", text, count=1)
    if new != text:
        readme.write_text(new)
    return True


def publish(name, markdown, readme_markdown=None, raw=None):
    """Write the result files and update the README section; prints where it went."""
    path = write_result(name, markdown, raw)
    print(f"wrote {path.relative_to(REPO)}" + (f" and {name}.json" if raw is not None else ""))
    if update_readme(name, readme_markdown if readme_markdown is not None else markdown):
        print(f"updated README.md section bench:{name}")
    else:
        print(f"README.md has no <!-- bench:{name}:start/end --> markers; left unchanged")
