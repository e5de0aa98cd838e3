"""training/model.py's fast forward against the plain one, and reading members back
(training/export.py `load_member`, training/reexport.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

TRAINING = Path(__file__).resolve().parents[1] / "training"
sys.path.insert(0, str(TRAINING))

import export  # noqa: E402
import model as model_module  # noqa: E402
from model import EdgeStage, PatchNet, gather_neighbors, masked_pool  # noqa: E402


def edge_features(feats, idx):
    """The 19 features of every edge, concatenated as the plain form of the first edge layer
    takes them (`model.EDGE_FEATURES`): (B, N, 7), (B, N, k) -> (B, N, k, 19)."""
    x, n, hint = feats[..., :3], feats[..., 3:6], feats[..., 6:7]
    xj = gather_neighbors(x, idx)
    nj = gather_neighbors(n, idx)
    hj = gather_neighbors(hint, idx)
    hi = hint.unsqueeze(2).expand_as(hj)
    d = xj - x.unsqueeze(2)
    ni = n.unsqueeze(2).expand_as(nj)
    return torch.cat(
        [
            x.unsqueeze(2).expand_as(xj), ni, d, nj,
            (ni * nj).sum(-1, keepdim=True), (ni * d).sum(-1, keepdim=True), (nj * d).sum(-1, keepdim=True),
            d.norm(dim=-1, keepdim=True), hi, hj, hi * hj,
        ],
        dim=-1,
    )


def _plain_stage(stage, h, idx, mask):
    """EdgeStage's forward in its plain form: the add and relu on every edge, the pooled
    features concatenated to every point."""
    a = stage.self_lin(h) - stage.nbr_lin(h)
    e = stage.norm(torch.relu(a.unsqueeze(2) + gather_neighbors(stage.nbr_lin(h), idx)).max(dim=2).values)
    g = stage.global_lin(masked_pool(e, mask))
    return stage.norm2(e + stage.point(torch.cat([e, g.unsqueeze(1).expand_as(e)], dim=-1)))


def _plain_logits(net, feats, knn, mask, stage_forward=_plain_stage):
    """PatchNet's forward in its plain form: the 19 edge features concatenated, the plain
    stages, the pooled features concatenated to every point."""
    idx = knn[:, :, : net.k]
    h = net.norm0(net.edge0(edge_features(feats, idx)).max(dim=2).values)
    stage_outputs = [h]
    for stage in net.stages:
        h = stage_forward(stage, h, idx, mask)
        stage_outputs.append(h)
    f = net.fuse(torch.cat(stage_outputs, dim=-1))
    g = masked_pool(f, mask)
    return net.head(torch.cat([f, g.unsqueeze(1).expand(-1, f.shape[1], -1)], dim=-1))


class PlainEdgeStage(EdgeStage):
    def forward(self, h, idx, mask):
        return _plain_stage(self, h, idx, mask)


class PlainPatchNet(PatchNet):
    """PatchNet with the plain forward (as the members before the fast forward were
    exported), each stage called as a module so that the graph's scopes name it."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for stage in self.stages:
            stage.__class__ = PlainEdgeStage

    def forward(self, feats, knn, mask):
        return _plain_logits(self, feats, knn, mask, lambda stage, *args: stage(*args))


def _batch(seed, b=3, n=70, k=24):
    rng = np.random.default_rng(seed)
    feats = rng.normal(size=(b, n, 7)).astype(np.float32)
    feats[..., 6] = rng.choice([-1.0, 1.0], size=(b, n))
    knn = rng.integers(0, n, size=(b, n, k)).astype(np.int64)
    knn[:, :, 0] = np.arange(n)
    mask = np.ones((b, n), dtype=np.float32)
    mask[1, 50:] = 0.0
    knn[1] = np.minimum(knn[1], 49)  # no real point has a padded neighbour
    return feats, knn, mask


@pytest.mark.parametrize("k, width, depth", [(16, 48, 3), (10, 32, 4)])
def test_the_fast_forward_equals_the_plain_one(k, width, depth):
    torch.manual_seed(0)
    net = PatchNet(k=k, width=width, depth=depth).eval()
    feats, knn, mask = (torch.from_numpy(a) for a in _batch(1))
    with torch.no_grad():
        fast = net(feats, knn, mask).numpy()
        plain = _plain_logits(net, feats, knn, mask).numpy()
    valid = mask.numpy() > 0
    assert np.abs(fast - plain)[valid].max() < 1e-4
    # ...and it is not the plain form by accident: a different weight changes it.
    with torch.no_grad():
        net.edge0[0].weight[:, model_module._PAIR_COLUMNS[0]] += 1.0
        assert np.abs(net(feats, knn, mask).numpy() - fast)[valid].max() > 1e-3


def test_the_fast_forward_trains_like_the_plain_one():
    torch.manual_seed(1)
    net = PatchNet(k=16, width=32, depth=2)
    feats, knn, mask = (torch.from_numpy(a) for a in _batch(2))
    grads = []
    for forward in (net, lambda *args: _plain_logits(net, *args)):
        net.zero_grad()
        forward(feats, knn, mask)[mask > 0].sum().backward()
        grads.append({name: p.grad.clone() for name, p in net.named_parameters()})
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], atol=1e-4, rtol=1e-3, msg=name)


def test_load_member_reads_back_an_export_and_a_folded_one(tmp_path):
    torch.manual_seed(2)
    net = PatchNet(k=16, width=32, depth=2).eval()
    path = export.export_member(net, tmp_path / "member_0.onnx", max_points=512, metadata={"seed": 7})
    loaded, meta = export.load_member(path)
    assert meta["seed"] == "7" and meta["k"] == "16" and meta["max_points"] == "512"
    for name, value in net.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, atol=0, rtol=0, msg=name)
    # The plain forward exported with folded constants (as the members before the fast forward
    # were): each linear weight is an unnamed, transposed MatMul input, found through its scope.
    folded = tmp_path / "folded.onnx"
    feats, knn, mask = (torch.from_numpy(a) for a in _batch(3, k=16))
    plain = PlainPatchNet(k=16, width=32, depth=2).eval()
    plain.load_state_dict(net.state_dict())
    torch.onnx.export(plain, (feats, knn, mask), str(folded), input_names=export.INPUT_NAMES,
                      output_names=export.OUTPUT_NAMES, opset_version=export.OPSET,
                      dynamic_axes={n: {0: "b", 1: "n"} for n in export.INPUT_NAMES + export.OUTPUT_NAMES},
                      do_constant_folding=True, dynamo=False)
    import onnx

    proto = onnx.load(str(folded))
    for key, value in {"k": "16", "width": "32", "depth": "2", "max_points": "512"}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(folded))
    assert not any(init.name == "edge0.2.weight" for init in proto.graph.initializer)
    again, _ = export.load_member(folded)
    for name, value in net.state_dict().items():
        torch.testing.assert_close(again.state_dict()[name], value, atol=0, rtol=0, msg=name)


def test_load_member_names_what_it_cannot_find(tmp_path):
    torch.manual_seed(3)
    path = export.export_member(PatchNet(k=16, width=32, depth=2).eval(), tmp_path / "m.onnx", max_points=512)
    import onnx

    proto = onnx.load(str(path))
    for entry in proto.metadata_props:
        if entry.key == "width":
            entry.value = "40"  # the weights are 32 wide
    onnx.save(proto, str(path))
    with pytest.raises(ValueError, match="shape"):
        export.load_member(path)


def test_reexport_keeps_the_logits_and_rewrites_the_parity(tmp_path):
    import reexport

    torch.manual_seed(4)
    models = tmp_path / "models"
    models.mkdir()
    nets = [PatchNet(k=16, width=32, depth=2).eval(), PatchNet(k=10, width=24, depth=3).eval()]
    for i, net in enumerate(nets):
        export.export_member(net, models / f"member_{i}.onnx", max_points=512, metadata={"member": i})
    feats, knn, mask = _batch(5, k=16)
    parity = tmp_path / "parity.npz"
    np.savez(parity, feats=feats, knn=knn, mask=mask, members=np.array(["member_0.onnx", "member_1.onnx"]))
    before = [export.onnx_logits(models / f"member_{i}.onnx", feats, knn, mask) for i in range(2)]
    out = tmp_path / "out"
    worst = reexport.reexport(models, out, parity, log=lambda *_: None)
    assert worst < 1e-5
    saved = np.load(parity)
    valid = mask > 0
    for i in range(2):
        after = export.onnx_logits(out / f"member_{i}.onnx", feats, knn, mask)
        assert np.abs(after - before[i])[valid].max() < 1e-5
        assert np.abs(saved[f"logits__member_{i}.onnx"] - after)[valid].max() < 1e-4
