"""Export ensemble members to ONNX and save the parity data the tests check them against."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from model import POINT_FEATURES

INPUT_NAMES = ["feats", "knn", "mask"]
OUTPUT_NAMES = ["logits"]
OPSET = 17


def export_member(model, path, *, max_points, metadata=None):
    """Write ``model`` to ``path`` (opset 17, dynamic batch and point axes) and check it."""
    import onnx

    path = Path(path)
    model = model.eval()
    b, n = 2, 64
    feats = torch.randn(b, n, POINT_FEATURES)
    knn = torch.randint(0, n, (b, n, model.k), dtype=torch.int64)
    mask = torch.ones(b, n)
    dynamic = {name: {0: "batch", 1: "points"} for name in INPUT_NAMES + OUTPUT_NAMES}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model, (feats, knn, mask), str(path), input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
            dynamic_axes=dynamic, opset_version=OPSET, do_constant_folding=True, dynamo=False,
        )
    proto = onnx.load(str(path))
    meta = {"k": str(model.k), "max_points": str(int(max_points)), "width": str(model.width), "depth": str(model.depth)}
    meta.update({key: str(value) for key, value in (metadata or {}).items()})
    del proto.metadata_props[:]
    for key, value in sorted(meta.items()):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(path))
    return path


def torch_logits(model, feats, knn, mask):
    with torch.no_grad():
        return model(torch.from_numpy(feats), torch.from_numpy(knn[:, :, : model.k].copy()), torch.from_numpy(mask)).numpy()


def save_parity(path, models, feats, knn, mask, names):
    """Save a padded batch of canonical patches and every member's torch logits for it."""
    arrays = {"feats": feats.astype(np.float32), "knn": knn.astype(np.int64), "mask": mask.astype(np.float32)}
    for name, model in zip(names, models):
        arrays[f"logits__{name}"] = torch_logits(model, feats, knn, mask).astype(np.float32)
    arrays["members"] = np.array(list(names))
    np.savez_compressed(path, **arrays)
    return path


def onnx_logits(path, feats, knn, mask):
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    k = session.get_inputs()[1].shape[-1]
    return session.run(["logits"], {"feats": feats, "knn": np.ascontiguousarray(knn[:, :, :k]), "mask": mask})[0]
