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
        # No constant folding: the parameters stay initializers named as in the state dict (so
        # `load_member` can read any member back); onnxruntime folds the weight transposes and
        # slices itself when it loads the graph.
        torch.onnx.export(
            model, (feats, knn, mask), str(path), input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
            dynamic_axes=dynamic, opset_version=OPSET, do_constant_folding=False, dynamo=False,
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


def load_member(path):
    """The `PatchNet` of an exported member, its weights read back from the graph.

    Members exported by `export_member` keep their parameters as initializers named as in the
    state dict. What is not found by name is read through the scope of the node that uses it:
    older, constant-folded exports have each linear layer's weight as a transposed, unnamed
    ``MatMul`` input (``/stages.0/point/point.2/MatMul`` is ``stages.0.point.2``), and the
    exporter shares equal layer-norm parameters between layers. The state dict must come out
    whole, with every shape right, or this raises.

    Returns
    -------
    (PatchNet, dict)
        The model in eval mode, and the graph's metadata (``k``, ``width``, ``depth``, ...).
    """
    import onnx
    from onnx import numpy_helper

    from model import PatchNet

    proto = onnx.load(str(path))
    meta = {entry.key: entry.value for entry in proto.metadata_props}
    model = PatchNet(k=int(meta["k"]), width=int(meta["width"]), depth=int(meta["depth"]))
    wanted = model.state_dict()
    arrays = {init.name: numpy_helper.to_array(init) for init in proto.graph.initializer}
    for node in proto.graph.node:  # parameters the exporter shares are Identity nodes of one
        if node.op_type == "Identity" and node.input[0] in arrays:
            arrays[node.output[0]] = arrays[node.input[0]]
    state = {name: arrays[name] for name in wanted if name in arrays}
    # The rest through the scope of the node that uses them: a folded export's linear weights
    # (transposed MatMul inputs), and layer norms whose equal parameters the exporter shares
    # (a fresh model's are all ones and zeros).
    for node in proto.graph.node:
        if node.op_type == "MatMul" and len(node.input) == 2 and node.input[1] in arrays:
            used = {_scope_module(node.name) + ".weight": arrays[node.input[1]].T}
        elif node.op_type == "LayerNormalization" and len(node.input) == 3:
            module = _scope_module(node.name)
            used = {module + ".weight": arrays.get(node.input[1]), module + ".bias": arrays.get(node.input[2])}
        else:
            continue
        for key, value in used.items():
            if key in wanted and key not in state and value is not None:
                state[key] = value
    missing = sorted(set(wanted) - set(state))
    if missing:
        raise ValueError(f"{path}: no weights found for {missing[:5]}{'...' if len(missing) > 5 else ''}")
    for name, value in state.items():
        if tuple(value.shape) != tuple(wanted[name].shape):
            raise ValueError(f"{path}: {name} has shape {value.shape}, the model wants {tuple(wanted[name].shape)}")
    model.load_state_dict({name: torch.from_numpy(np.array(value, dtype=np.float32)) for name, value in state.items()})
    return model.eval(), meta


def _scope_module(node_name):
    """``/stages.0/point/point.2/MatMul`` -> ``stages.0.point.2`` (each scope names its module
    by its path from the scope above, which it repeats)."""
    scopes = node_name.strip("/").split("/")[:-1]
    path = scopes[0] if scopes else ""
    for parent, scope in zip(scopes, scopes[1:]):
        path += scope[len(parent):] if scope.startswith(parent + ".") else "." + scope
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
