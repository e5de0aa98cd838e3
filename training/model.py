"""The point network of one ensemble member.

A graph network on the patch's static kNN graph (indices are an input, computed in numpy) with
global context at every stage, so that the receptive field is the whole patch:

* an edge layer on explicit edge features (relative position, both normals, their dot products,
  both points' hints from the network-free rule and whether they agree),
* ``depth`` light edge-convolution layers ``h_i' = max_j act(A h_i + B h_j)`` (the edge MLP is
  split into per-point matmuls, then one gather), each followed by a masked global max+mean pool
  of the patch mixed back into every point,
* a head on every point's concatenated stage features and the patch-wide pooled feature, two
  logits per point (index 1 = "flip").

Everything is masked: padded points never reach real points (no real point has a padded
neighbour, pooling ignores them), so predictions do not depend on the batch composition.

The forward passes are written for inference speed (the exported graph runs them as written),
in forms equal to the plain ones: the edge convolution's ``max_j relu(a_i + b_j)`` is
``relu(a_i + max_j b_j)`` (relu and adding ``a_i`` are monotone, so even the rounding is the
same), which takes the add and the relu off the (B, N, k, C) edges; the first edge layer's
linear map of the 19 concatenated edge features is split into what depends on the point, on
the neighbour and on the pair (`pair_features`), so only 5 pair features are made per edge;
the second edge layer's bias is added after the max; a linear layer of a point's features
next to the patch's pooled ones applies its pooled part once a patch (`_linear_of_pair`).
"""

from __future__ import annotations

import torch
from torch import nn


#: Inputs per point: xyz, normal, hint (see dipole_rs.network.patch_features).
POINT_FEATURES = 7
#: Features per edge in the first layer, in the columns of its weight: x_i, n_i, d = x_j - x_i,
#: n_j (3 each), n_i.n_j, n_i.d, n_j.d, |d|, h_i, h_j, h_i h_j.
EDGE_FEATURES = 19


#: Columns of the first edge layer's weight that `pair_features` feed (the rest are linear in
#: the point's or the neighbour's own features).
_PAIR_COLUMNS = [12, 13, 14, 15, 18]


def pair_features(x, n, hint, idx):
    """The edge features that depend on both ends (columns `_PAIR_COLUMNS` of the 19):
    n_i.n_j, n_i.d, n_j.d, |d|, h_i h_j -> (B, N, k, 5)."""
    xj = gather_neighbors(x, idx)
    nj = gather_neighbors(n, idx)
    hj = gather_neighbors(hint, idx)
    d = xj - x.unsqueeze(2)
    ni = n.unsqueeze(2)
    return torch.cat(
        [(ni * nj).sum(-1, keepdim=True), (ni * d).sum(-1, keepdim=True), (nj * d).sum(-1, keepdim=True),
         d.norm(dim=-1, keepdim=True), hint.unsqueeze(2) * hj],
        dim=-1,
    )


def _linear_of_pair(linear, h, g):
    """``linear`` of every point's features ``h`` (B, N, C) next to the patch's ``g`` (B, G):
    the same map as ``linear(cat([h, g expanded], -1))``, the pooled part applied once a patch."""
    c = h.shape[-1]
    return h @ linear.weight[:, :c].T + (g @ linear.weight[:, c:].T + linear.bias).unsqueeze(1)


def gather_neighbors(h, idx):
    """(B, N, C) features gathered at (B, N, k) indices -> (B, N, k, C)."""
    b, n, c = h.shape
    k = idx.shape[2]
    offset = (torch.arange(b, device=h.device, dtype=idx.dtype) * n).view(b, 1, 1)
    flat = (idx + offset).reshape(-1)
    return h.reshape(b * n, c).index_select(0, flat).reshape(b, n, k, c)


def masked_pool(h, mask):
    """Masked max and mean over points: (B, N, C), (B, N) -> (B, 2C)."""
    m = mask.unsqueeze(-1)
    very_negative = torch.full_like(h, -1e4)
    hmax = torch.where(m > 0, h, very_negative).amax(dim=1)
    hmean = (h * m).sum(dim=1) / m.sum(dim=1).clamp(min=1.0)
    return torch.cat([hmax, hmean], dim=-1)


class EdgeStage(nn.Module):
    """Light edge convolution plus global context and a residual point MLP."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.self_lin = nn.Linear(c_in, c_out)
        self.nbr_lin = nn.Linear(c_in, c_out, bias=False)
        self.norm = nn.LayerNorm(c_out)
        self.global_lin = nn.Linear(2 * c_out, c_out)
        self.point = nn.Sequential(nn.Linear(2 * c_out, c_out), nn.GELU(), nn.Linear(c_out, c_out))
        self.norm2 = nn.LayerNorm(c_out)
        self.act = nn.GELU()

    def forward(self, h, idx, mask):
        b = self.nbr_lin(h)
        a = self.self_lin(h) - b  # A h_i - B h_i
        # max_j relu(a_i + B h_j) == relu(a_i + max_j B h_j): a_i and relu are monotone.
        e = torch.relu(a + gather_neighbors(b, idx).max(dim=2).values)
        e = self.norm(e)
        g = self.global_lin(masked_pool(e, mask))
        return self.norm2(e + self.point[2](self.point[1](_linear_of_pair(self.point[0], e, g))))


class PatchNet(nn.Module):
    """Two logits per point for a padded batch of canonical patches."""

    def __init__(self, k=16, width=64, depth=3, head=128):
        super().__init__()
        self.k = k
        self.width = width
        self.depth = depth
        self.edge0 = nn.Sequential(nn.Linear(EDGE_FEATURES, width), nn.ReLU(), nn.Linear(width, width))
        self.norm0 = nn.LayerNorm(width)
        self.stages = nn.ModuleList([EdgeStage(width, width) for _ in range(depth)])
        cat = width * (depth + 1)
        self.fuse = nn.Sequential(nn.Linear(cat, head), nn.GELU())
        self.head = nn.Sequential(nn.Linear(head + 2 * head, head), nn.GELU(), nn.Linear(head, head // 2), nn.GELU(), nn.Linear(head // 2, 2))

    def forward(self, feats, knn, mask):
        idx = knn[:, :, : self.k]
        first, second = self.edge0[0], self.edge0[2]
        # The first edge layer on the 19 edge features (`EDGE_FEATURES`), as point +
        # neighbour + pair terms (see the module notes); the same linear map.
        w = first.weight  # (width, 19)
        x, n, hint = feats[..., :3], feats[..., 3:6], feats[..., 6:7]
        point_part = x @ (w[:, 0:3] - w[:, 6:9]).T + n @ w[:, 3:6].T + hint @ w[:, 16:17].T + first.bias
        neighbour_part = x @ w[:, 6:9].T + n @ w[:, 9:12].T + hint @ w[:, 17:18].T
        pair = pair_features(x, n, hint, idx)
        pre = point_part.unsqueeze(2) + gather_neighbors(neighbour_part, idx) + pair @ w[:, _PAIR_COLUMNS].T
        h = self.norm0((torch.relu(pre) @ second.weight.T).max(dim=2).values + second.bias)
        feats_all = [h]
        for stage in self.stages:
            h = stage(h, idx, mask)
            feats_all.append(h)
        f = self.fuse(torch.cat(feats_all, dim=-1))
        g = masked_pool(f, mask)
        return self.head[1:](_linear_of_pair(self.head[0], f, g))


def count_parameters(model):
    return sum(p.numel() for p in model.parameters())
