"""Train the patch-coherence ensemble and export it to ONNX.

    python training/train.py                 # the shipped ensemble -> python/dipole_rs/models
    python training/train.py --quick --out /tmp/m   # tiny data and model, under a minute

Every member is a `model.PatchNet` trained with cross-entropy on the paper's labels (a point is
"flip" when its normal is in the minority class of agreement with the true normals, after
orienting the patch away from a random reference point and flipping normals at random). Members
differ in neighbourhood size, width/depth, seed and training subset. Output: ``member_<i>.onnx``,
``card.json`` and, for the shipped ensemble, ``tests/data/network_parity.npz``.

The members train at once, one forked process each with ``--threads`` torch threads (default 1;
``--jobs`` caps the processes), so a 3-member run keeps the 2 cores busy. Data go through the
built package's ``dipole_rs._core`` (``prepare`` with `orient`'s patch sizes, then the MST hints)
and are cached under ``training/runs/cache``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import data  # noqa: E402

MEMBER_VARIANTS = [
    {"k": 16, "width": 48, "depth": 3, "subset": 1.0},
    {"k": 24, "width": 40, "depth": 3, "subset": 0.85},
    {"k": 10, "width": 48, "depth": 4, "subset": 0.85},
    {"k": 20, "width": 40, "depth": 4, "subset": 0.85},
    {"k": 12, "width": 48, "depth": 3, "subset": 0.85},
]


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny data and model (a smoke test, < 60 s)")
    ap.add_argument("--out", type=Path, default=data.ROOT / "python" / "dipole_rs" / "models")
    ap.add_argument("--members", type=int, default=3)
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps per member")
    ap.add_argument("--seed", type=int, default=20210713)
    ap.add_argument("--model-version", default="v4", help="the version the card names (dipole-rs-cli --version shows it)")
    ap.add_argument("--jobs", type=int, default=None, help="members trained at once, one process each (default: all)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per member process")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--points-per-batch", type=int, default=None)
    ap.add_argument("--clouds-per-mesh", type=int, default=None)
    ap.add_argument("--proc-per-kind", type=int, default=None)
    ap.add_argument("--max-points", type=int, default=1536)
    ap.add_argument("--cache", type=Path, default=HERE / "runs" / "cache")
    ap.add_argument("--parity", type=Path, default=None, help="where to save the parity batch (default: tests/data for the shipped run, none with --quick)")
    return ap.parse_args(argv)


def config_from(args):
    if args.quick:
        cfg = {
            "meshes": ["decimated-knight.off"], "clouds_per_mesh": 1,
            "kinds": {"torus": 1, "box": 1}, "val_kinds": {"torus": 1}, "test_meshes": [],
            "n_range": [3000, 4000], "steps": 25, "points_per_batch": 4096, "warmup": 5,
            "variants": [{"k": 8, "width": 16, "depth": 1, "subset": 1.0}],
        }
    else:
        cfg = {
            "meshes": data.TRAIN_MESHES, "clouds_per_mesh": 6,
            "kinds": {k: 7 for k in data.PROCEDURAL_KINDS}, "val_kinds": {k: 1 for k in data.PROCEDURAL_KINDS},
            "test_meshes": data.HELD_OUT_MESHES, "n_range": [10000, 30000], "steps": 2400,
            "points_per_batch": 6144, "warmup": 100, "variants": MEMBER_VARIANTS,
        }
    if args.clouds_per_mesh is not None:
        cfg["clouds_per_mesh"] = args.clouds_per_mesh
    if args.proc_per_kind is not None:
        cfg["kinds"] = {k: args.proc_per_kind for k in cfg["kinds"]}
    if args.steps is not None:
        cfg["steps"] = args.steps
    if args.points_per_batch is not None:
        cfg["points_per_batch"] = args.points_per_batch
    cfg.update({"seed": args.seed, "lr": args.lr, "max_points": args.max_points, "knn_store": 24,
                "keep_planar": 0.15, "p_flip_max": 0.1, "centroid_prob": 0.3, "reflect_prob": 0.25,
                "weight_decay": 1e-4, "members": args.members, "quick": bool(args.quick)})
    return cfg


def log(*a):
    print(*a, flush=True)


def build_data(cfg, args):
    rng = np.random.default_rng(cfg["seed"])
    common = dict(max_points=cfg["max_points"], knn_k=cfg["knn_store"], keep_planar=cfg["keep_planar"], log=log)
    train_specs = data.cloud_specs(cfg["kinds"], cfg["meshes"], cfg["clouds_per_mesh"], rng, n_range=cfg["n_range"])
    val_specs = data.cloud_specs(cfg["val_kinds"], [], 0, rng, n_range=cfg["n_range"])
    test_specs = data.cloud_specs({}, cfg["test_meshes"], 2, rng, n_range=cfg["n_range"])
    sets = {}
    for name, specs in (("train", train_specs), ("val", val_specs), ("test", test_specs)):
        if not specs:
            sets[name] = (None, {"clouds": 0})
            continue
        key = {"specs": [s.__dict__ for s in specs], "max_points": cfg["max_points"], "knn": cfg["knn_store"],
               "keep_planar": cfg["keep_planar"], "patch_size": data.PATCH_SIZE,
               "min_patch_size": data.MIN_PATCH_SIZE, "k": data.K, "version": 4}
        log(f"data: {name}: {len(specs)} clouds")
        sets[name] = data.cached_patchset(args.cache, key, lambda specs=specs: data.build_patchset(specs, **common))
        log(f"data: {name}: {len(sets[name][0])} patches, {sets[name][0].offsets[-1]} points")
    return sets


def fixed_eval_inputs(ps, seed, cfg, centroid):
    """Deterministic augmented copies of every patch (identical for every member)."""
    rng = np.random.default_rng(seed)
    batches = data.make_batches(ps.sizes(), rng, cfg["points_per_batch"], shuffle=False)
    out = []
    for batch in batches:
        out.append(data.collate(ps, batch, rng, cfg["knn_store"], p_flip_max=cfg["p_flip_max"],
                                centroid_prob=1.0 if centroid else 0.0, reflect_prob=0.0, train=False))
    return out


def predict_probs(model, inputs):
    import torch

    model.eval()
    probs = []
    with torch.no_grad():
        for feats, knn, mask, _ in inputs:
            logits = model(torch.from_numpy(feats), torch.from_numpy(knn), torch.from_numpy(mask))
            probs.append(torch.softmax(logits, dim=-1)[..., 1].numpy().astype(np.float64))
    return probs


def metrics(probs, inputs):
    """Point accuracy, the no-flip and MST-rule baselines, and mean patch coherence after the flips."""
    correct = total = base = mst = 0
    coherence = []
    for p, (feats, _, mask, labels) in zip(probs, inputs):
        valid = mask > 0
        pred = p > 0.5
        correct += int(np.sum((pred == (labels == 1)) & valid))
        base += int(np.sum((labels == 0) & valid))
        total += int(valid.sum())
        # The network-free rule alone: flip the points whose hint is in the patch's minority.
        hint = feats[..., 6] > 0
        share = (hint * valid).sum(axis=1, keepdims=True) / np.maximum(valid.sum(axis=1, keepdims=True), 1)
        mst_pred = hint != (share >= 0.5)
        mst += int(np.sum((mst_pred == (labels == 1)) & valid))
        for row in range(len(mask)):
            v = valid[row]
            wrong = pred[row][v] != (labels[row][v] == 1)  # disagrees with the majority after flips
            coherence.append(max(wrong.mean(), 1 - wrong.mean()))
    coherence = np.asarray(coherence)
    return {"accuracy": round(correct / max(total, 1), 5), "no_flip_baseline": round(base / max(total, 1), 5),
            "mst_baseline": round(mst / max(total, 1), 5),
            "mean_patch_coherence": round(float(coherence.mean()), 5), "patches_coherent_99": round(float(np.mean(coherence >= 0.99)), 5),
            "patches": int(len(coherence)), "points": int(total)}


def train_member(index, variant, cfg, train_ps, args):
    import torch

    from model import PatchNet, count_parameters

    seed = cfg["seed"] + 1000 * index
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if variant["subset"] < 1.0:
        sources = np.unique(train_ps.source)
        chosen = set(rng.choice(sources, size=max(1, int(round(variant["subset"] * len(sources)))), replace=False).tolist())
        ps = train_ps.subset(np.flatnonzero([s in chosen for s in train_ps.source]))
    else:
        ps = train_ps
    model = PatchNet(k=variant["k"], width=variant["width"], depth=variant["depth"])
    params = count_parameters(model)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    steps, warmup = cfg["steps"], cfg["warmup"]

    def lr_at(step):
        if step < warmup:
            return (step + 1) / warmup
        t = (step - warmup) / max(1, steps - warmup)
        return 0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    sizes = ps.sizes()
    batches, bi, epoch = [], 0, 0
    t0 = time.time()
    running = []
    log(f"member {index}: {variant}, {params} parameters, {len(ps)} patches, seed {seed}")
    model.train()
    for step in range(steps):
        if bi >= len(batches):
            batches, bi = data.make_batches(sizes, rng, cfg["points_per_batch"]), 0
            epoch += 1
        feats, knn, mask, labels = data.collate(ps, batches[bi], rng, variant["k"], p_flip_max=cfg["p_flip_max"],
                                                centroid_prob=cfg["centroid_prob"], reflect_prob=cfg["reflect_prob"])
        bi += 1
        logits = model(torch.from_numpy(feats), torch.from_numpy(knn), torch.from_numpy(mask))
        m = torch.from_numpy(mask).reshape(-1)
        loss = (torch.nn.functional.cross_entropy(logits.reshape(-1, 2), torch.from_numpy(labels).reshape(-1), reduction="none") * m).sum() / m.sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        running.append(loss.item())
        if (step + 1) % max(1, steps // 20) == 0 or step + 1 == steps:
            log(f"  member {index} step {step + 1}/{steps} epoch {epoch} loss {np.mean(running):.4f} {time.time() - t0:.0f}s")
            running = []
    seconds = time.time() - t0
    return model, {"index": index, "seed": seed, "parameters": params, "train_patches": len(ps),
                   "train_sources": int(len(np.unique(ps.source))), "epochs": epoch, "steps": steps,
                   "train_seconds": round(seconds, 1), **variant}


_SHARED = {}


def _member_job(job):
    """Train and evaluate one member (in a forked worker): returns its info, probs, weights."""
    import torch

    index, variant, cfg, args = job
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    model, info = train_member(index, variant, cfg, _SHARED["train"], args)
    info["validation"], probs = {}, {}
    for name, inputs in _SHARED["evals"].items():
        probs[name] = predict_probs(model, inputs)
        info["validation"][name] = metrics(probs[name], inputs)
    log(f"member {index}: " + json.dumps(info["validation"]))
    return info, probs, {k: v.detach().clone() for k, v in model.state_dict().items()}


def main(argv=None):
    args = parse_args(argv)
    t_start = time.time()
    cfg = config_from(args)
    log(f"config: {json.dumps({k: v for k, v in cfg.items() if k not in ('kinds', 'val_kinds', 'variants')})}")
    sets = build_data(cfg, args)
    train_ps, train_stats = sets["train"]
    data_seconds = time.time() - t_start
    evals = {}
    for name in ("val", "test"):
        ps, _ = sets[name]
        if ps is None:
            continue
        evals[f"{name}_centroid"] = fixed_eval_inputs(ps, cfg["seed"] + 7, cfg, centroid=True)
        evals[f"{name}_random_ref"] = fixed_eval_inputs(ps, cfg["seed"] + 11, cfg, centroid=False)

    args.out.mkdir(parents=True, exist_ok=True)
    for old in args.out.glob("member_*.onnx"):
        old.unlink()
    variants = [cfg["variants"][i % len(cfg["variants"])] for i in range(args.members)]
    jobs = [(i, v, cfg, args) for i, v in enumerate(variants)]
    n_jobs = max(1, min(args.jobs or len(jobs), len(jobs)))
    _SHARED.update(train=train_ps, evals=evals)
    t_train = time.time()
    if n_jobs == 1:
        results = [_member_job(job) for job in jobs]
    else:
        # Fork before torch runs anything in this process, so the workers start clean.
        import multiprocessing as mp

        with mp.get_context("fork").Pool(n_jobs) as pool:
            results = pool.map(_member_job, jobs, chunksize=1)
    train_seconds = time.time() - t_train

    import torch

    import export
    from export import export_member, save_parity
    from model import PatchNet

    torch.set_num_threads(max(1, args.threads))
    models, members, probs_all = [], [], {name: [] for name in evals}
    for (info, probs, state), variant in zip(results, variants):
        model = PatchNet(k=variant["k"], width=variant["width"], depth=variant["depth"])
        model.load_state_dict(state)
        model.eval()
        path = export_member(model, args.out / f"member_{info['index']}.onnx", max_points=cfg["max_points"],
                             metadata={"member": info["index"], "seed": info["seed"], "producer": "training/train.py"})
        info["file"] = path.name
        for name in evals:
            probs_all[name].append(probs[name])
        models.append(model)
        members.append(info)

    ensemble = {}
    for name, inputs in evals.items():
        mean = [np.mean([p[b] for p in probs_all[name]], axis=0) for b in range(len(inputs))]
        ensemble[name] = metrics(mean, inputs)
    log("ensemble: " + json.dumps(ensemble))

    parity_path = args.parity if args.parity is not None else (None if args.quick else data.ROOT / "tests" / "data" / "network_parity.npz")
    if parity_path is not None and "val_centroid" in evals:
        feats, knn, mask, _ = _parity_batch(evals["val_centroid"])
        parity_path.parent.mkdir(parents=True, exist_ok=True)
        save_parity(parity_path, models, feats, knn, mask, [m["file"] for m in members])
        worst = max(float(np.abs(export.onnx_logits(args.out / m["file"], feats, knn, mask) - export.torch_logits(mod, feats, knn, mask)).max())
                    for m, mod in zip(members, models))
        log(f"parity: saved {parity_path}, onnx vs torch max abs diff {worst:.2e}")

    val_ps, val_stats = sets["val"]
    test_ps, test_stats = sets["test"]
    card = {
        "name": "dipole-rs patch coherence ensemble",
        "model_version": args.model_version if not args.quick else f"{args.model_version}-quick",
        "paper": "Metzer et al. 2021, Orienting Point Clouds with Dipole Propagation (Ensemble Training)",
        "task": "per-point probability that the normal disagrees with the patch's majority orientation",
        "inputs": {"feats": "(B,N,7) float32 patch_features: PCA-frame xyz (unit RMS) + normals + MST hint (+1 keep, -1 flip)",
                   "knn": "(B,N,k) int64 patch_knn, self first, k per member", "mask": "(B,N) float32"},
        "outputs": {"logits": "(B,N,2) float32, index 1 = flip"},
        "max_points": cfg["max_points"],
        "members": members,
        "ensemble_validation": ensemble,
        "validation_sets": {
            "val": "procedural shapes of every kind, new seeds (never trained on)",
            "test": "held-out benchmark meshes " + ", ".join(cfg["test_meshes"]) + " (never trained on, not used for any choice)",
            "_centroid": "normals oriented away from the patch centroid (as at inference) + random flips p~U[0,0.1]",
            "_random_ref": "normals oriented away from a random point of the patch's bounding box + random flips",
        },
        "data": {
            "prepare": f"dipole_rs._core.prepare(k={data.K}, patch_size={data.PATCH_SIZE}, min_patch_size={data.MIN_PATCH_SIZE}) + network.mst_hints",
            "train_meshes": cfg["meshes"], "clouds_per_mesh": cfg["clouds_per_mesh"],
            "procedural_kinds": cfg["kinds"], "held_out_meshes": data.HELD_OUT_MESHES,
            "points_per_cloud": cfg["n_range"], "noise_fraction_of_diagonal": [0.0, 0.008], "density_ratio": [1.0, 10.0],
            "train": {k: train_stats.get(k) for k in ("clouds", "points", "patches_total", "patches_nonplanar", "kept_patches", "kept_points")},
            "val": {k: val_stats.get(k) for k in ("clouds", "points", "patches_total", "patches_nonplanar", "kept_patches", "kept_points")},
            "test": {k: test_stats.get(k) for k in ("clouds", "points", "patches_total", "patches_nonplanar", "kept_patches", "kept_points")},
            "failed_shapes": train_stats.get("failed", []),
        },
        "hyper_parameters": {k: cfg[k] for k in ("steps", "warmup", "points_per_batch", "lr", "weight_decay", "max_points", "keep_planar",
                                                 "p_flip_max", "centroid_prob", "reflect_prob", "seed", "quick")},
        "optimizer": "AdamW, linear warm-up then cosine to 2% of lr, grad-norm clip 1.0, masked cross-entropy",
        "seconds": {"data": round(data_seconds, 1), "data_from_cache": bool(train_stats.get("cached", False)),
                    "data_build_when_built": train_stats.get("seconds"), "training": round(train_seconds, 1), "total": round(time.time() - t_start, 1)},
        "torch_threads_per_member": args.threads,
        "parallel_members": n_jobs,
        "versions": _versions(),
    }
    (args.out / "card.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"done in {time.time() - t_start:.0f}s -> {args.out}")
    return 0


def _parity_batch(inputs, count=4):
    """A padded batch of a few validation patches of different sizes."""
    rows = []
    for b in (0, len(inputs) // 2, len(inputs) - 1):
        feats, knn, mask, labels = inputs[b]
        rows.append((feats[0], knn[0], mask[0]))
        if len(rows) >= count:
            break
    feats, knn, mask, _ = inputs[len(inputs) // 3]
    rows.append((feats[-1], knn[-1], mask[-1]))
    width = max(len(r[0]) for r in rows)
    K = rows[0][1].shape[1]
    f = np.zeros((len(rows), width, rows[0][0].shape[-1]), np.float32)
    kk = np.broadcast_to(np.arange(width)[None, :, None], (len(rows), width, K)).copy()
    m = np.zeros((len(rows), width), np.float32)
    for i, (a, b, c) in enumerate(rows):
        f[i, : len(a)], kk[i, : len(a)], m[i, : len(a)] = a, b, c
    return f, kk.astype(np.int64), m, None


def _versions():
    import onnx
    import torch

    try:
        import onnxruntime

        ort = onnxruntime.__version__
    except ImportError:  # pragma: no cover
        ort = None
    return {"torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": ort, "numpy": np.__version__,
            "python": platform.python_version(), "opset": 17, "cpu_count": os.cpu_count()}


if __name__ == "__main__":
    sys.exit(main())
