"""Training data for the patch-coherence ensemble (paper: Method / Input Patch Data).

Clouds are sampled from watertight meshes (the closed test meshes minus the held-out benchmark
set, plus procedural shapes made here with trimesh and manifold booleans), with Gaussian noise and
non-uniform density. Each cloud goes through the same Rust stages as inference (normals, patches
and the MST hints); every kept patch is put in the canonical PCA frame of `dipole_rs.network`
and stored with its estimated (unoriented) normals, hints and true normals. The orientation, the random flips and the
labels are drawn per batch by `augment`, exactly as the paper describes.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MESH_DIR = ROOT / "data" / "meshes"

#: Closed meshes the ensemble trains on.
TRAIN_MESHES = ["3holes.off", "arm.obj", "cheburashka.obj", "decimated-knight.off", "screwdriver.off", "spot.obj"]
#: The benchmark evaluates on these: never trained on, only reported as a test set.
HELD_OUT_MESHES = ["cow.obj", "fandisk.obj", "homer.obj", "bumpy-cube.obj"]

PROCEDURAL_KINDS = [
    "box",
    "box_union",
    "cup",
    "slab",
    "parallel_sheets",
    "comb",
    "tube",
    "shell_cap",
    "torus",
    "capsule",
    "dented_box",
    "blobs",
    "stairs",
    "cylinder_union",
    "terrain",
]


def _load_module(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def import_package_modules():
    """``network`` and ``sampling`` straight from ``python/dipole_rs`` in this tree.

    Loaded from the source files (not the installed package, which may be an older copy) so
    that training always uses the same `canonical_patch` and `patch_knn` as the runner that will
    ship with the models. The native ``dipole_rs._core`` comes from the installed package.
    """
    src = ROOT / "python" / "dipole_rs"
    network = _load_module("_dipole_network", src / "network.py")
    sampling = _load_module("_dipole_sampling", src / "sampling.py")
    return network, sampling


network, sampling = import_package_modules()


# --------------------------------------------------------------------------------------------
# prepare: the Rust stages inference uses
# --------------------------------------------------------------------------------------------

#: Patch sizes of the data: what `dipole_rs.orient` uses on clouds of 10 000 points and more
#: (`pipeline.auto_patch_size`; min half of it), so that the network trains on the patches it
#: will see (tests/test_training_data.py checks they agree). The shipped ensemble
#: (model card v4) was trained at 60 / 30, before the default became 30 / 15; it measured
#: better on the smaller patches as it is (bench/accuracy.py).
PATCH_SIZE = 30
MIN_PATCH_SIZE = 15
#: Neighbours of normal estimation and of the MST hints: what `orient` picks on clean and
#: mildly noisy clouds (`dipole_rs.auto_k`; heavier noise gets more at inference).
K = 20


def core():
    """The native ``dipole_rs._core``, with a clear error when the package is not built."""
    try:
        from dipole_rs import _core
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("training needs the built package: pip install -e . (or maturin develop)") from exc
    return _core


def prepare(points, *, k=K, grid=0, patch_size=PATCH_SIZE, min_patch_size=MIN_PATCH_SIZE):
    """Normals, patches and MST hints of a cloud, by the functions `orient(network=True)` runs.

    Returns a dict of the ``_core.prepare`` cloud's arrays (points, normals, labels, planar,
    areas, spacing, k, knn) plus ``"hints"`` ((n,) float32, `network.mst_hints` on its graph).
    """
    _core = core()
    cloud = _core.prepare(np.ascontiguousarray(points, dtype=np.float64), k=k, method="jet", grid=grid,
                          min_patch_size=min_patch_size, patch_size=patch_size)
    out = {name: getattr(cloud, name) for name in ("points", "normals", "labels", "planar", "areas", "spacing", "k", "knn")}
    out["hints"] = network.mst_hints(out["points"], out["normals"], out["labels"], out["k"], knn=out["knn"])
    return out


def _rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
        ]
    )


def _box(extents, center=(0, 0, 0), rotation=None):
    import trimesh

    m = trimesh.creation.box(extents=extents)
    if rotation is not None:
        t = np.eye(4)
        t[:3, :3] = rotation
        m.apply_transform(t)
    m.apply_translation(center)
    return m


def _union(meshes):
    import trimesh

    return trimesh.boolean.union(meshes, engine="manifold")


def _difference(a, b):
    import trimesh

    return trimesh.boolean.difference([a, b], engine="manifold")


def procedural_shape(kind, rng):
    """A random watertight mesh of the given kind, about unit size, randomly rotated."""
    import trimesh

    t = float(rng.uniform(0.015, 0.08))  # wall / slab thickness: down to 1.5-2 point spacings
    if kind == "box":
        mesh = _box(rng.uniform(0.3, 1.0, size=3))
    elif kind == "box_union":
        parts = [_box(rng.uniform(0.15, 0.7, size=3), rng.uniform(-0.25, 0.25, size=3), _rotation(rng) if rng.random() < 0.5 else None) for _ in range(rng.integers(2, 5))]
        mesh = _union(parts)
    elif kind == "cup":
        outer = rng.uniform(0.4, 1.0, size=3)
        inner = outer - 2 * t
        shift = np.array([0, 0, t + outer[2] / 2])
        mesh = _difference(_box(outer), _box([inner[0], inner[1], outer[2]], shift))
    elif kind == "slab":
        ext = np.array([rng.uniform(0.5, 1.0), rng.uniform(0.3, 1.0), t])
        mesh = _box(ext)
        if rng.random() < 0.5:  # a bent slab: two slabs meeting at an angle
            angle = rng.uniform(0.3, 2.4)
            rot = trimesh.transformations.rotation_matrix(angle, [0, 1, 0])[:3, :3]
            other = _box(ext, rot @ np.array([ext[0] / 2, 0, 0]) + np.array([ext[0] / 2, 0, 0]), rot)
            mesh = _union([mesh, other])
    elif kind == "parallel_sheets":
        gap = float(rng.uniform(0.02, 0.12))
        ext = np.array([rng.uniform(0.5, 1.0), rng.uniform(0.4, 1.0), t])
        sheets = [_box(ext, [0, 0, i * (t + gap)]) for i in range(rng.integers(2, 4))]
        if rng.random() < 0.6:  # joined by a wall at one end, like a folded sheet
            height = (len(sheets) - 1) * (t + gap) + t
            sheets.append(_box([t, ext[1], height], [ext[0] / 2 - t / 2, 0, height / 2 - t / 2]))
        mesh = _union(sheets)
    elif kind == "comb":
        base = np.array([rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.8), rng.uniform(0.05, 0.2)])
        fins = int(rng.integers(3, 7))
        gap = float(rng.uniform(0.03, 0.12))
        height = float(rng.uniform(0.2, 0.6))
        parts = [_box(base)]
        for i in range(fins):
            x = -base[0] / 2 + t / 2 + i * (t + gap)
            if x > base[0] / 2:
                break
            parts.append(_box([t, base[1], height], [x, 0, base[2] / 2 + height / 2 - 0.001]))
        mesh = _union(parts)
    elif kind == "tube":
        r = float(rng.uniform(0.15, 0.45))
        h = float(rng.uniform(0.4, 1.0))
        outer = trimesh.creation.cylinder(radius=r, height=h, sections=48)
        inner = trimesh.creation.cylinder(radius=r - t, height=h * (1.2 if rng.random() < 0.6 else 0.8), sections=48)
        if rng.random() >= 0.6:
            inner.apply_translation([0, 0, h * 0.15])
        mesh = _difference(outer, inner)
    elif kind == "shell_cap":
        r = float(rng.uniform(0.3, 0.6))
        outer = trimesh.creation.icosphere(subdivisions=3, radius=r)
        inner = trimesh.creation.icosphere(subdivisions=3, radius=r - t)
        shell = _difference(outer, inner)
        cut = _box([3 * r, 3 * r, 2 * r], [0, 0, -r * rng.uniform(0.7, 1.4)])
        mesh = _difference(shell, cut)
    elif kind == "torus":
        major = float(rng.uniform(0.25, 0.45))
        minor = float(rng.uniform(0.04, 0.6 * major))
        mesh = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=48, minor_sections=24)
    elif kind == "capsule":
        parts = [trimesh.creation.capsule(height=float(rng.uniform(0.2, 0.8)), radius=float(rng.uniform(0.05, 0.25)), count=[24, 24]) for _ in range(rng.integers(1, 4))]
        for part in parts[1:]:
            tr = np.eye(4)
            tr[:3, :3] = _rotation(rng)
            part.apply_transform(tr)
            part.apply_translation(rng.uniform(-0.2, 0.2, size=3))
        mesh = parts[0] if len(parts) == 1 else _union(parts)
    elif kind == "dented_box":
        ext = rng.uniform(0.4, 1.0, size=3)
        mesh = _box(ext)
        for _ in range(rng.integers(1, 5)):
            r = float(rng.uniform(0.08, 0.3))
            c = rng.uniform(-0.5, 0.5, size=3) * ext
            c[rng.integers(3)] = ext[rng.integers(3)] / 2 * rng.choice([-1, 1])
            sphere = trimesh.creation.icosphere(subdivisions=3, radius=r)
            sphere.apply_translation(c)
            mesh = _difference(mesh, sphere) if rng.random() < 0.7 else _union([mesh, sphere])
    elif kind == "blobs":
        spheres = []
        for _ in range(rng.integers(2, 6)):
            s = trimesh.creation.icosphere(subdivisions=3, radius=float(rng.uniform(0.1, 0.3)))
            s.apply_scale(rng.uniform(0.6, 1.4, size=3))
            s.apply_translation(rng.uniform(-0.25, 0.25, size=3))
            spheres.append(s)
        mesh = _union(spheres)
    elif kind == "stairs":
        steps = int(rng.integers(2, 6))
        w, d, h = float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.08, 0.2)), float(rng.uniform(0.05, 0.2))
        mesh = _union([_box([d, w, h * (i + 1)], [i * d, 0, h * (i + 1) / 2]) for i in range(steps)])
    elif kind == "cylinder_union":
        parts = []
        for _ in range(rng.integers(2, 4)):
            c = trimesh.creation.cylinder(radius=float(rng.uniform(0.05, 0.25)), height=float(rng.uniform(0.3, 0.9)), sections=40)
            tr = np.eye(4)
            tr[:3, :3] = _rotation(rng)
            c.apply_transform(tr)
            c.apply_translation(rng.uniform(-0.15, 0.15, size=3))
            parts.append(c)
        mesh = _union(parts)
    elif kind == "terrain":
        # A slab whose top is a bumpy height field: the open reliefs of scans, closed.
        ext = np.array([rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0), rng.uniform(0.15, 0.4)])
        box = _box(ext)
        vertices, faces = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.03)
        mesh = trimesh.Trimesh(vertices, faces)
        mesh.merge_vertices()
        top = mesh.vertices[:, 2] > ext[2] / 2 - 1e-9
        x, y = mesh.vertices[top, 0], mesh.vertices[top, 1]
        height = np.zeros(int(top.sum()))
        for _ in range(rng.integers(3, 9)):
            c = rng.uniform(-0.5, 0.5, size=2) * ext[:2]
            r = rng.uniform(0.04, 0.25)
            height += rng.uniform(-0.08, 0.12) * np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2) / (2 * r * r))
        border = np.minimum(ext[0] / 2 - np.abs(x), ext[1] / 2 - np.abs(y))
        mesh.vertices[top, 2] += height * np.clip(border / 0.05, 0.0, 1.0)  # flat rim: clean side walls
    else:
        raise ValueError(f"unknown procedural kind {kind!r}")
    tr = np.eye(4)
    tr[:3, :3] = _rotation(rng)
    mesh.apply_transform(tr)
    mesh.merge_vertices()
    if not mesh.is_watertight:
        raise RuntimeError(f"procedural {kind} is not watertight")
    if mesh.volume < 0:
        mesh.invert()
    return mesh


# --------------------------------------------------------------------------------------------
# patches
# --------------------------------------------------------------------------------------------


@dataclass
class PatchSet:
    """Canonical patches, concatenated: patch i is rows ``offsets[i]:offsets[i+1]``."""

    xyz: np.ndarray  # (T, 3) float32
    est: np.ndarray  # (T, 3) float32, estimated normals, arbitrary sign
    hint: np.ndarray  # (T,) int8, +1 / -1: the MST rule keeps / flips `est`
    true: np.ndarray  # (T, 3) float32, true outward normals
    knn: np.ndarray  # (T, K) int16/int32, indices local to the patch
    offsets: np.ndarray  # (P+1,) int64
    source: np.ndarray  # (P,) int32, index into `sources`
    planar: np.ndarray  # (P,) bool
    sources: list = field(default_factory=list)

    def __len__(self):
        return len(self.offsets) - 1

    def sizes(self):
        return np.diff(self.offsets)

    def patch(self, i):
        s, e = self.offsets[i], self.offsets[i + 1]
        return self.xyz[s:e], self.est[s:e], self.hint[s:e], self.true[s:e], self.knn[s:e]

    def subset(self, keep):
        keep = np.asarray(keep, dtype=np.int64)
        parts = [np.arange(self.offsets[i], self.offsets[i + 1]) for i in keep]
        rows = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
        sizes = self.sizes()[keep]
        return PatchSet(
            self.xyz[rows], self.est[rows], self.hint[rows], self.true[rows], self.knn[rows],
            np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64), self.source[keep], self.planar[keep], self.sources,
        )

    def save(self, path):
        np.savez(path, xyz=self.xyz, est=self.est, hint=self.hint, true=self.true, knn=self.knn, offsets=self.offsets,
                 source=self.source, planar=self.planar, sources=json.dumps(self.sources))

    @classmethod
    def load(cls, path):
        z = np.load(path)
        return cls(z["xyz"], z["est"], z["hint"], z["true"], z["knn"], z["offsets"], z["source"], z["planar"], json.loads(str(z["sources"])))


def cloud_patches(points, true_normals, rng, *, max_points, knn_k, keep_planar, grid=0):
    """Run `prepare` on a cloud and cut it into canonical training patches."""
    out = prepare(points, grid=grid)
    p, est, labels, planar = out["points"], out["normals"], out["labels"], np.asarray(out["planar"], dtype=bool)
    hints = out["hints"]
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(planar) + 1))
    patches = []
    for pid in range(len(planar)):
        idx = order[bounds[pid] : bounds[pid + 1]]
        if len(idx) < 16:
            continue
        if planar[pid] and rng.random() >= keep_planar:
            continue
        if len(idx) > max_points:
            idx = np.sort(rng.choice(idx, size=max_points, replace=False))
        c_est = network.canonical_patch(p[idx], est[idx])
        c_true = network.canonical_patch(p[idx], true_normals[idx])
        knn = network.patch_knn(c_est[:, :3], knn_k)
        patches.append((c_est[:, :3], c_est[:, 3:], hints[idx].astype(np.int8), c_true[:, 3:], knn, bool(planar[pid])))
    return patches, len(planar), int(np.sum(~planar))


@dataclass
class CloudSpec:
    name: str  # mesh file name or "proc:<kind>"
    seed: int
    n: int
    noise: float
    density_ratio: float
    grid: int


def cloud_specs(kind_counts, meshes, mesh_clouds, rng, *, n_range, quick=False):
    """The list of clouds to sample: every mesh ``mesh_clouds`` times plus procedural shapes."""
    specs = []
    names = [m for m in meshes for _ in range(mesh_clouds)] + [f"proc:{k}" for k, c in kind_counts.items() for _ in range(c)]
    for name in names:
        specs.append(CloudSpec(
            name=name,
            seed=int(rng.integers(2**31)),
            n=int(rng.integers(n_range[0], n_range[1] + 1)),
            noise=float(rng.uniform(0.0, 0.008)) if rng.random() < 0.85 else 0.0,
            density_ratio=float(np.exp(rng.uniform(0.0, np.log(10.0)))),
            grid=0,
        ))
    return specs


def build_patchset(specs, *, max_points, knn_k, keep_planar, log=print):
    """Sample, prepare and cut every cloud of ``specs``."""
    xyz, est, hint, true, knn, sizes, source, planar, sources = [], [], [], [], [], [], [], [], []
    stats = {"clouds": 0, "points": 0, "patches_total": 0, "patches_nonplanar": 0, "failed": []}
    t0 = time.time()
    for si, spec in enumerate(specs):
        rng = np.random.default_rng(spec.seed)
        try:
            if spec.name.startswith("proc:"):
                mesh = procedural_shape(spec.name[5:], rng)
            else:
                mesh = sampling.load_mesh(MESH_DIR / spec.name)
            pts, nrm = sampling.sample_cloud(mesh, spec.n, noise=spec.noise, density_ratio=spec.density_ratio, seed=spec.seed)
            patches, total, nonplanar = cloud_patches(pts, nrm, rng, max_points=max_points, knn_k=knn_k, keep_planar=keep_planar, grid=spec.grid)
        except Exception as exc:  # noqa: BLE001 - a failed boolean: skip the shape, record it
            stats["failed"].append(f"{spec.name}#{spec.seed}: {exc}")
            log(f"  skip {spec.name}: {exc}")
            continue
        stats["clouds"] += 1
        stats["points"] += spec.n
        stats["patches_total"] += total
        stats["patches_nonplanar"] += nonplanar
        sources.append({"name": spec.name, "seed": spec.seed, "n": spec.n, "noise": round(spec.noise, 5), "density_ratio": round(spec.density_ratio, 3)})
        for x, e, h, t, kn, pl in patches:
            xyz.append(x)
            est.append(e)
            hint.append(h)
            true.append(t)
            knn.append(kn.astype(np.int16 if max_points < 32767 else np.int32))
            sizes.append(len(x))
            source.append(len(sources) - 1)
            planar.append(pl)
        if (si + 1) % 10 == 0 or si + 1 == len(specs):
            log(f"  clouds {si + 1}/{len(specs)}: {len(sizes)} patches, {time.time() - t0:.0f}s")
    if not sizes:
        raise RuntimeError("no training patches")
    ps = PatchSet(
        np.concatenate(xyz).astype(np.float32), np.concatenate(est).astype(np.float32), np.concatenate(hint).astype(np.int8),
        np.concatenate(true).astype(np.float32),
        np.concatenate(knn), np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64),
        np.asarray(source, dtype=np.int32), np.asarray(planar, dtype=bool), sources,
    )
    stats["kept_patches"] = len(ps)
    stats["kept_points"] = int(ps.offsets[-1])
    stats["seconds"] = round(time.time() - t0, 1)
    return ps, stats


def cached_patchset(cache_dir, key_obj, build):
    """Build a PatchSet once per configuration and keep it under ``cache_dir``."""
    key = hashlib.sha1(json.dumps(key_obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
    cache_dir = Path(cache_dir)
    path = cache_dir / f"patches-{key}.npz"
    meta = cache_dir / f"patches-{key}.json"
    if path.exists() and meta.exists():
        return PatchSet.load(path), {**json.loads(meta.read_text()), "cached": True}
    ps, stats = build()
    cache_dir.mkdir(parents=True, exist_ok=True)
    ps.save(path)
    meta.write_text(json.dumps(stats))
    return ps, stats


# --------------------------------------------------------------------------------------------
# augmentation and batches
# --------------------------------------------------------------------------------------------


def augment(xyz, est, hint, true, rng, *, p_flip_max=0.1, centroid_prob=0.3, reflect_prob=0.25, train=True):
    """One draw of the paper's augmentation for one canonical patch.

    Normals are oriented away from a reference point (the centroid with probability
    ``centroid_prob``, else uniform in the patch's bounding box), then each is flipped with
    probability ``p ~ U[0, p_flip_max]``. The label of a point is 1 ("flip") when its oriented
    normal is in the minority class of agreement with the true normal. The hint column follows
    the normals: it says whether the MST rule's orientation agrees with the normal as given.

    Returns feats (m, 7) float32 and labels (m,) int64.
    """
    xyz = xyz.astype(np.float32, copy=True)
    est = est.astype(np.float32, copy=True)
    true = true.astype(np.float32, copy=True)
    if train and reflect_prob > 0:
        signs = np.where(rng.random(3) < reflect_prob, -1.0, 1.0).astype(np.float32)
        xyz *= signs
        est *= signs
        true *= signs
    sign = np.ones(len(est), dtype=np.float32)  # input normal = sign * est
    if rng.random() < centroid_prob:
        ref = xyz.mean(axis=0)
    else:
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        ref = lo + rng.random(3).astype(np.float32) * (hi - lo)
    sign[np.einsum("ij,ij->i", est, xyz - ref) < 0] *= -1
    p = rng.uniform(0.0, p_flip_max)
    sign[rng.random(len(est)) < p] *= -1
    if train and rng.random() < 0.5:
        sign = -sign
    est *= sign[:, None]
    agree = np.einsum("ij,ij->i", est, true) > 0
    majority = agree.mean() >= 0.5
    labels = (agree != majority).astype(np.int64)
    hints = (sign * hint.astype(np.float32))[:, None]
    return np.concatenate([xyz, est, hints], axis=1), labels


def make_batches(sizes, rng, points_per_batch, max_batch=64, shuffle=True):
    """Batches of patch indices of similar sizes, at most ``points_per_batch`` padded points."""
    order = rng.permutation(len(sizes)) if shuffle else np.arange(len(sizes))
    batches = []
    chunk = 256
    for s in range(0, len(order), chunk):
        part = order[s : s + chunk]
        part = part[np.argsort(sizes[part], kind="stable")]
        cur, width = [], 0
        for i in part:
            w = max(width, sizes[i])
            if cur and (w * (len(cur) + 1) > points_per_batch or len(cur) >= max_batch):
                batches.append(np.array(cur))
                cur, w = [], sizes[i]
            cur.append(i)
            width = w
        if cur:
            batches.append(np.array(cur))
    if shuffle:
        batches = [batches[i] for i in rng.permutation(len(batches))]
    return batches


def collate(ps, batch, rng, k, **aug):
    """Padded arrays (feats, knn, mask, labels) for a batch of patch indices."""
    sizes = ps.sizes()[batch]
    width = int(sizes.max())
    b = len(batch)
    feats = np.zeros((b, width, network.N_FEATURES), dtype=np.float32)
    knn = np.broadcast_to(np.arange(width, dtype=np.int64)[None, :, None], (b, width, k)).copy()
    mask = np.zeros((b, width), dtype=np.float32)
    labels = np.zeros((b, width), dtype=np.int64)
    for row, i in enumerate(batch):
        xyz, est, hint, true, kn = ps.patch(i)
        f, y = augment(xyz, est, hint, true, rng, **aug)
        m = len(f)
        feats[row, :m] = f
        knn[row, :m] = kn[:, :k]
        mask[row, :m] = 1.0
        labels[row, :m] = y
    return feats, knn, mask, labels
