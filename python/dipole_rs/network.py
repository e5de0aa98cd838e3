"""Learned patch coherence: the paper's ensemble of point networks, run with onnxruntime.

Every non-planar patch is put in its PCA frame (`canonical_patch`) and passed to each member of
the ensemble, which predicts per point the probability that its normal disagrees with the
majority orientation of the patch. Besides positions and normals, every point carries one hint:
whether the network-free rule (minimum-spanning-tree propagation inside the patch,
`dipole_rs._core.coherent_patches`) keeps its normal as it is (+1) or flips it (-1). The network
learns where that rule goes wrong (across creases, thin walls and noise) instead of having to
rediscover what it gets right. The members' probabilities are averaged; points whose mean
probability exceeds 1/2 are flipped, and ``max(p, 1 - p)`` is the point's confidence.

The members are ONNX graphs (``member_*.onnx``, trained by ``training/train.py``) with three
inputs:

* ``feats`` (B, N, 7) float32: canonical positions and normals (`canonical_patch`), then the
  hint (`patch_features`),
* ``knn`` (B, N, k) int64: the k nearest neighbours of each point within its patch (self first;
  `patch_knn`), ``k`` fixed per member and read from the graph,
* ``mask`` (B, N) float32: 1 for real points, 0 for padding,

and one output, ``logits`` (B, N, 2); index 1 is "flip". Patches are padded to a common size
within a batch; padding never influences real points (pooling is masked and no real point has a
padded neighbour), so a patch's prediction does not depend on which patches share its batch.

Patches with more points than a member was trained for (``max_points``, stored in the graph's
metadata) are subsampled deterministically; every other point takes the decision of its nearest
sampled point, transferred through the sign of the dot product of their normals.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np

__all__ = [
    "PatchEnsemble",
    "canonical_patch",
    "patch_features",
    "mst_hints",
    "patch_knn",
    "coherent_patches",
    "default_models_dir",
]

#: Largest patch a member sees at once unless its metadata says otherwise.
DEFAULT_MAX_POINTS = 1536
#: Columns of a member's ``feats`` input: xyz, normal, hint.
N_FEATURES = 7
#: Points per padded batch (batch size times padded patch size) the runner aims for.
_POINTS_PER_BATCH = 32768
#: A batch closes before its padded points would exceed this multiple of its real points:
#: every padded point costs as much as a real one (the members ran about twice as fast on a
#: 10k-point noisy cow, whose 50 patches of 8-201 points had been padded to 3 times their
#: points in one batch), while each extra batch costs little (one call per member).
_MAX_PADDING = 1.25


def default_models_dir() -> Path:
    """Folder of the shipped ensemble (package data ``dipole_rs/models``)."""
    from importlib import resources

    try:
        return Path(str(resources.files("dipole_rs") / "models"))
    except (ModuleNotFoundError, TypeError):  # pragma: no cover - loaded outside the package
        return Path(__file__).resolve().parent / "models"


def canonical_patch(points, normals) -> np.ndarray:
    """A patch in its PCA frame, as the network sees it.

    The patch is centred at its centroid, rotated so that the axes are its principal directions
    (largest variance first, the third is the smallest, roughly the surface normal), and scaled
    to unit RMS radius. The sign of each of the first two axes makes the third moment of the
    coordinates along it non-negative; the third axis completes a right-handed frame. Normals
    are rotated the same way (not scaled).

    Parameters
    ----------
    points : (m, 3) float
    normals : (m, 3) float

    Returns
    -------
    (m, 6) float32
        Columns 0-2 positions, 3-5 normals.
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise ValueError(f"points and normals must both be (m, 3), got {p.shape} and {n.shape}")
    if len(p) == 0:
        return np.zeros((0, 6), dtype=np.float32)
    return _canonical_patches(p, n, np.array([0, len(p)]))


def _canonical_patches(points, normals, bounds):
    """`canonical_patch` of every patch at once: patch i is rows ``bounds[i]:bounds[i + 1]`` of
    (N, 3) float64 `points` and `normals` (each at least one row). Returns (N, 6) float32."""
    sizes = np.diff(bounds)
    starts = bounds[:-1]
    of_row = np.repeat(np.arange(len(sizes)), sizes)

    def per_patch(values):  # sums over each patch's rows
        return np.add.reduceat(values, starts, axis=0)

    x = points - (per_patch(points) / sizes[:, None])[of_row]
    cov = per_patch(x[:, :, None] * x[:, None, :]) / sizes[:, None, None]
    _, vectors = np.linalg.eigh(cov)  # ascending eigenvalues
    axes = vectors[:, :, ::-1].copy()  # largest variance first
    # eigh's signs are arbitrary: fix each of the first two axes by the third moment.
    for j in range(2):
        t = np.einsum("ij,ij->i", x, axes[of_row, :, j])
        skew = per_patch(t**3)
        scale = per_patch(np.abs(t) ** 3)
        scale = np.where(scale == 0, 1.0, scale)
        # Symmetric along this axis: fall back on the largest component being positive.
        largest = axes[np.arange(len(sizes)), np.argmax(np.abs(axes[:, :, j]), axis=1), j]
        flip = np.where(np.abs(skew) <= 1e-9 * scale, largest < 0, skew < 0)
        axes[flip, :, j] *= -1.0
    axes[:, :, 2] = np.cross(axes[:, :, 0], axes[:, :, 1])
    rotation = axes[of_row]
    y = np.einsum("ij,ijk->ik", x, rotation)
    rms = np.sqrt(per_patch(np.einsum("ij,ij->i", y, y)) / sizes)
    rms = np.where(np.isfinite(rms) & (rms > 1e-12), rms, 1.0)
    out = np.empty((len(points), 6), dtype=np.float32)
    out[:, :3] = y / rms[of_row, None]
    out[:, 3:] = np.einsum("ij,ijk->ik", normals, rotation)
    return out


def patch_features(points, normals, hints) -> np.ndarray:
    """The network's input for one patch: `canonical_patch` plus the hint column.

    Parameters
    ----------
    points : (m, 3) float
    normals : (m, 3) float
    hints : (m,) float
        +1 where the network-free rule keeps the normal, -1 where it flips it (`mst_hints`).

    Returns
    -------
    (m, 7) float32
    """
    hints = np.asarray(hints, dtype=np.float32).reshape(-1)
    base = canonical_patch(points, normals)
    if len(hints) != len(base):
        raise ValueError(f"hints has {len(hints)} entries but the patch has {len(base)} points")
    return np.concatenate([base, hints[:, None]], axis=1)


def mst_hints(points, normals, labels, k: int = 20, knn=None) -> np.ndarray:
    """+1 where minimum-spanning-tree propagation inside each patch keeps a normal, -1 where it
    flips it.

    Parameters
    ----------
    points : (n, 3) float
    normals : (n, 3) float
    labels : (n,) int
        Patch id of every point.
    k : int, optional
        Neighbours of the kNN graph the spanning trees are cut from.
    knn : (n, k) uint32, optional
        That graph, as `_core.prepare` returns it (built here when not given).

    Returns
    -------
    (n,) float32
    """
    from dipole_rs import _core  # absolute: training loads this file outside the package

    points = np.ascontiguousarray(points, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0, dtype=np.float32)
    coherent = _core.coherent_patches(points, normals, np.ascontiguousarray(labels, dtype=np.int64), k=int(k), knn=knn)
    return np.where(np.einsum("ij,ij->i", coherent, normals) >= 0, 1.0, -1.0).astype(np.float32)


def patch_knn(xyz, k: int) -> np.ndarray:
    """k nearest neighbours of every point of a (small) patch, self first, by brute force.

    Parameters
    ----------
    xyz : (m, 3) float
    k : int

    Returns
    -------
    (m, k) int64
        Row i lists i first, then the other points by increasing distance (ties by index).
        With fewer than ``k`` points the list repeats cyclically.
    """
    a = np.asarray(xyz, dtype=np.float64)
    m = len(a)
    if m == 0:
        return np.zeros((0, k), dtype=np.int64)
    sq = np.einsum("ij,ij->i", a, a)
    d = sq[:, None] + sq[None, :] - 2.0 * (a @ a.T)
    np.fill_diagonal(d, -1.0)
    kk = min(k, m)
    if kk < m:
        part = np.argpartition(d, kk - 1, axis=1)[:, :kk]
    else:
        part = np.broadcast_to(np.arange(m), (m, m)).copy()
    dist = np.take_along_axis(d, part, axis=1)
    order = np.lexsort((part, dist), axis=1)
    idx = np.take_along_axis(part, order, axis=1)
    if kk < k:
        idx = np.tile(idx, (1, -(-k // kk)))[:, :k]
    return np.ascontiguousarray(idx, dtype=np.int64)


def _subsample_indices(m: int, size: int) -> np.ndarray:
    """Deterministic uniform subsample of ``size`` out of ``m`` indices, sorted."""
    rng = np.random.default_rng(0x5EED + m)
    return np.sort(rng.choice(m, size=size, replace=False))


def _nearest(queries, refs, chunk: int = 2048) -> np.ndarray:
    """Index of the nearest ref of every query (brute force, chunked)."""
    refs = np.asarray(refs, dtype=np.float64)
    rsq = np.einsum("ij,ij->i", refs, refs)
    out = np.empty(len(queries), dtype=np.int64)
    for s in range(0, len(queries), chunk):
        q = np.asarray(queries[s : s + chunk], dtype=np.float64)
        d = rsq[None, :] - 2.0 * (q @ refs.T)
        out[s : s + chunk] = np.argmin(d, axis=1)
    return out


class PatchEnsemble:
    """The ensemble of ONNX members in a folder, averaged.

    Parameters
    ----------
    models_dir : str or Path, optional
        Folder with ``*.onnx`` members (default: the shipped ensemble).
    threads : int, optional
        onnxruntime intra-op threads (default: ``os.cpu_count()``).
    batch_size : int, optional
        Most patches per inference call.
    """

    def __init__(self, models_dir=None, *, threads=None, batch_size: int = 64):
        import onnxruntime as ort

        self.models_dir = Path(models_dir) if models_dir is not None else default_models_dir()
        paths = sorted(self.models_dir.glob("*.onnx"))
        if not paths:
            raise FileNotFoundError(f"no *.onnx members in {self.models_dir}")
        self.batch_size = max(1, int(batch_size))
        options = ort.SessionOptions()
        options.intra_op_num_threads = int(threads or os.cpu_count() or 1)
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3
        # No busy-waiting between ops: on a shared or busy CPU spinning threads slow it down.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.paths = paths
        self.sessions = []
        self.k = []
        self.max_points = []
        for path in paths:
            session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
            inputs = {i.name: i for i in session.get_inputs()}
            missing = {"feats", "knn", "mask"} - set(inputs)
            if missing:
                raise ValueError(f"{path.name}: missing inputs {sorted(missing)}")
            width = inputs["feats"].shape[-1]
            if width != N_FEATURES:
                raise ValueError(f"{path.name}: feats has {width} columns, this runner gives {N_FEATURES} (retrain with training/train.py)")
            k = inputs["knn"].shape[-1]
            meta = session.get_modelmeta().custom_metadata_map
            if not isinstance(k, int):
                k = int(meta.get("k", 16))
            self.sessions.append(session)
            self.k.append(int(k))
            self.max_points.append(int(meta.get("max_points", DEFAULT_MAX_POINTS)))
        self.max_k = max(self.k)
        self.patch_limit = min(self.max_points)
        card = self.models_dir / "card.json"
        self.card = json.loads(card.read_text()) if card.exists() else None

    def __len__(self):
        return len(self.sessions)

    def run_padded(self, feats, knn, mask):
        """Mean flip probability of the members on one padded batch.

        Parameters
        ----------
        feats : (B, N, 7) float32
        knn : (B, N, K) int64, K >= every member's k (each member uses the first k columns)
        mask : (B, N) float32

        Returns
        -------
        (B, N) float64
        """
        total = np.zeros(mask.shape, dtype=np.float64)
        for session, k in zip(self.sessions, self.k):
            logits = session.run(
                ["logits"],
                {"feats": feats, "knn": np.ascontiguousarray(knn[:, :, :k]), "mask": mask},
            )[0].astype(np.float64)
            total += _softmax_flip(logits)
        return total / len(self.sessions)

    def predict(self, patches):
        """Ensemble flip probability of every point of every patch.

        Parameters
        ----------
        patches : list of (m_i, 7) float32
            Network inputs (`patch_features`).

        Returns
        -------
        list of (m_i,) float64
            Mean over members of the probability that the point's normal should be flipped.
        """
        patches = [np.asarray(p, dtype=np.float32) for p in patches]
        # What each patch is run on: itself, or a deterministic subsample of it.
        inputs, subsets = [], []
        for p in patches:
            if len(p) > self.patch_limit:
                sub = _subsample_indices(len(p), self.patch_limit)
                inputs.append(p[sub])
                subsets.append(sub)
            else:
                inputs.append(p)
                subsets.append(None)
        probs = [None] * len(inputs)
        order = sorted((i for i in range(len(inputs)) if len(inputs[i]) > 0), key=lambda i: (len(inputs[i]), i))
        for i in range(len(inputs)):
            if len(inputs[i]) == 0:
                probs[i] = np.zeros(0, dtype=np.float64)
        start = 0
        while start < len(order):
            batch = [order[start]]
            width = len(inputs[order[start]])
            real = width
            while start + len(batch) < len(order) and len(batch) < self.batch_size:
                nxt = order[start + len(batch)]
                new_width = len(inputs[nxt])
                padded = (len(batch) + 1) * new_width
                if padded > _POINTS_PER_BATCH or padded > _MAX_PADDING * (real + new_width):
                    break
                batch.append(nxt)
                width = new_width
                real += new_width
            feats = np.zeros((len(batch), width, N_FEATURES), dtype=np.float32)
            knn = np.broadcast_to(np.arange(width, dtype=np.int64)[None, :, None], (len(batch), width, self.max_k)).copy()
            mask = np.zeros((len(batch), width), dtype=np.float32)
            for row, i in enumerate(batch):
                p = inputs[i]
                feats[row, : len(p)] = p
                knn[row, : len(p)] = patch_knn(p[:, :3], self.max_k)
                mask[row, : len(p)] = 1.0
            out = self.run_padded(feats, knn, mask)
            for row, i in enumerate(batch):
                probs[i] = out[row, : len(inputs[i])]
            start += len(batch)
        result = []
        for p, sub, prob in zip(patches, subsets, probs):
            if sub is None:
                result.append(prob)
                continue
            # Transfer to the other points: each takes its nearest sampled point's final
            # orientation, so a point flips when its normal then disagrees with it.
            full = np.empty(len(p), dtype=np.float64)
            full[sub] = prob
            rest = np.setdiff1d(np.arange(len(p)), sub, assume_unique=True)
            near = sub[_nearest(p[rest, :3], p[sub, :3])]
            agree = np.einsum("ij,ij->i", p[rest, 3:6].astype(np.float64), p[near, 3:6].astype(np.float64)) >= 0
            pn = full[near]
            full[rest] = np.where(agree, pn, 1.0 - pn)
            result.append(full)
        return result


def _softmax_flip(logits):
    """P(class 1) of (..., 2) logits, stably."""
    d = logits[..., 0] - logits[..., 1]
    return 1.0 / (1.0 + np.exp(np.clip(d, -60.0, 60.0)))


@functools.lru_cache(maxsize=4)
def _cached_ensemble(models_dir: str, batch_size: int) -> PatchEnsemble:
    return PatchEnsemble(models_dir, batch_size=batch_size)


#: The network counts only where the ensemble is at least this sure. Chosen on the benchmark
#: clouds of the meshes the network trained on, the open meshes and the thin shapes, never on
#: the held-out meshes (bench/accuracy.py, mean outward there: 0.9530 for the network alone,
#: 0.9557 at 0.7, 0.9591 at 0.8, 0.9604 at 0.9, 0.9594 at 0.95; the rule alone 0.9557).
TRUST = 0.9


def coherent_patches(points, normals, labels, planar, *, k: int = 20, knn=None, rule=None, decided=None, trust: float = TRUST, models_dir=None, batch_size: int = 64):
    """Make every non-planar patch coherent with the ensemble's flip predictions.

    The ensemble sees each patch with the network-free rule's decisions as hints. Its decision
    and confidence count only where its confidence reaches `trust`; elsewhere the rule decides
    (its arbitrary per-patch sign aligned with the network's by a vote) and the point gets the
    lowest confidence, 1/2.

    Parameters
    ----------
    points : (n, 3) float
        The cloud in the unit cube (as `prepare` returns it).
    normals : (n, 3) float
        Unit normals, each patch oriented away from its centroid.
    labels : (n,) int
        Patch id of every point, ``0 .. P-1``.
    planar : (P,) bool
        Planar patches are left as they are.
    k : int, optional
        Neighbours of the graph behind the hints (`mst_hints`).
    knn : (n, k) uint32, optional
        That graph, from `_core.prepare` (built when not given).
    rule : (n, 3) float, optional
        The network-free rule's coherent normals (`PreparedCloud.coherent_patches`), when the
        caller has them: then `k` and `knn` are not used.
    decided : (P,) bool, optional
        Patches the caller's own evidence decides (certain hints): they take the rule's
        result without the network, with confidence 1 like planar ones.
    trust : float, optional
        Confidence in [0.5, 1] the network needs to count (0.5: always the network; above 1:
        never).
    models_dir : str or Path, optional
        Ensemble folder (default: the shipped one).
    batch_size : int, optional
        Most patches per inference call.

    Returns
    -------
    normals : (n, 3) float64
        Input normals with the decided flips applied in non-planar patches.
    confidence : (n,) float64
        ``max(p, 1 - p)`` of the ensemble's mean flip probability where it reaches `trust`,
        else 1/2; in [0.5, 1]. 1.0 in planar and decided patches.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.array(normals, dtype=np.float64, copy=True)
    labels = np.asarray(labels, dtype=np.int64)
    planar = np.asarray(planar, dtype=bool)
    n = len(points)
    if points.shape != (n, 3) or normals.shape != (n, 3) or labels.shape != (n,):
        raise ValueError("points, normals must be (n, 3) and labels (n,)")
    if n and (labels.min() < 0 or labels.max() >= len(planar)):
        raise ValueError("labels must lie in 0 .. len(planar) - 1")
    trust = float(trust)
    if not trust >= 0.5:
        raise ValueError(f"trust must be at least 0.5, got {trust}")
    confidence = np.ones(n, dtype=np.float64)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(len(planar) + 1))
    if decided is not None:
        decided = np.asarray(decided, dtype=bool)
        if decided.shape != planar.shape:
            raise ValueError(f"decided must have shape {planar.shape} like planar, got {decided.shape}")
    if not np.any(~planar):
        return normals, confidence
    if rule is None:
        hints = mst_hints(points, normals, labels, k, knn)
    else:
        rule = np.asarray(rule, dtype=np.float64)
        if rule.shape != (n, 3):
            raise ValueError(f"rule must have shape ({n}, 3), got {rule.shape}")
        hints = np.where(np.einsum("ij,ij->i", rule, normals) >= 0, 1.0, -1.0).astype(np.float32)
    members = []
    for pid in range(len(planar)):
        idx = order[bounds[pid] : bounds[pid + 1]]
        if planar[pid] or len(idx) == 0:
            continue
        if decided is not None and decided[pid]:
            normals[idx[hints[idx] < 0]] *= -1.0
            continue
        members.append(idx)
    if not members:
        return normals, confidence
    # Every patch's `patch_features`, in one pass over all of them.
    rows = np.concatenate(members)
    edges = np.concatenate([[0], np.cumsum([len(idx) for idx in members])])
    features = np.concatenate([_canonical_patches(points[rows], normals[rows], edges),
                               hints[rows, None].astype(np.float32)], axis=1)
    patches = [features[a:b] for a, b in zip(edges[:-1], edges[1:])]
    directory = str(Path(models_dir).resolve()) if models_dir is not None else str(default_models_dir())
    ensemble = _cached_ensemble(directory, int(batch_size))
    for idx, prob in zip(members, ensemble.predict(patches)):
        flip = prob > 0.5
        sure = np.maximum(prob, 1.0 - prob)
        # The rule's flips, up to the sign of the whole patch: align it with the network's.
        rule_flip = hints[idx] < 0
        agree = flip == rule_flip
        if agree.mean() < 0.5:
            agree = ~agree
        counts = sure >= trust
        flip = np.where(counts | agree, flip, ~flip)
        normals[idx[flip]] *= -1.0
        confidence[idx] = np.where(counts, sure, 0.5)
    return normals, confidence
