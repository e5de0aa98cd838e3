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
"""

from __future__ import annotations

import torch
from torch import nn


#: Inputs per point: xyz, normal, hint (see dipole_rs.network.patch_features).
POINT_FEATURES = 7
#: Features per edge in the first layer.
EDGE_FEATURES = 19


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
        a = self.self_lin(h) - self.nbr_lin(h)  # A h_i - B h_i
        bj = gather_neighbors(self.nbr_lin(h), idx)  # B h_j
        e = torch.relu(a.unsqueeze(2) + bj).max(dim=2).values
        e = self.norm(e)
        g = self.global_lin(masked_pool(e, mask))
        z = torch.cat([e, g.unsqueeze(1).expand_as(e)], dim=-1)
        return self.norm2(e + self.point(z))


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
        x, n, hint = feats[..., :3], feats[..., 3:6], feats[..., 6:7]
        xj = gather_neighbors(x, idx)
        nj = gather_neighbors(n, idx)
        hj = gather_neighbors(hint, idx)
        hi = hint.unsqueeze(2).expand_as(hj)
        d = xj - x.unsqueeze(2)
        ni = n.unsqueeze(2).expand_as(nj)
        edge = torch.cat(
            [
                x.unsqueeze(2).expand_as(xj), ni, d, nj,
                (ni * nj).sum(-1, keepdim=True), (ni * d).sum(-1, keepdim=True), (nj * d).sum(-1, keepdim=True),
                d.norm(dim=-1, keepdim=True), hi, hj, hi * hj,
            ],
            dim=-1,
        )
        h = self.norm0(self.edge0(edge).max(dim=2).values)
        feats_all = [h]
        for stage in self.stages:
            h = stage(h, idx, mask)
            feats_all.append(h)
        f = self.fuse(torch.cat(feats_all, dim=-1))
        g = masked_pool(f, mask)
        return self.head(torch.cat([f, g.unsqueeze(1).expand(-1, f.shape[1], -1)], dim=-1))


def count_parameters(model):
    return sum(p.numel() for p in model.parameters())
