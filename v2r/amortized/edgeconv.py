"""EdgeConv (DGCNN, Wang et al. 2019) over k-nearest-neighbour graphs, plain torch.

``h'_i = max_{j ∈ N(i)} σ(Θ [h_i, h_j − h_i, g_ij])``: an MLP on each edge of the kNN graph,
max-pooled over the neighbours, so per-point features are equivariant to a permutation of
the points. ``g_ij`` are optional fixed edge attributes; :func:`ppf_attributes` gives the
rotation-invariant ones of the matching encoder (point-pair features: distance and the
three angles between the normals and the edge). A :class:`DGCNN` stacks EdgeConvs and
concatenates the features of all layers.

The edge MLP is one linear layer, split as ``Θ [h_i, h_j − h_i, g] = (A − B) h_i + B h_j + G g``,
so the (N, C) → (N, C') products are done once per point rather than once per edge and
an edge costs only a gather and an add (DGCNN's own trick).
"""

from __future__ import annotations

import torch
from torch import nn


def knn_indices(points: torch.Tensor, k: int) -> torch.Tensor:
    """(N, k) int64: the k nearest neighbours of each point, itself excluded, nearest first.

    points: (N, D) any coordinates (positions in mm or normalised, or features), N > k.
    Brute force (N² distances): exact and fast for the ~1-2 k points of the encoders.
    """
    n = points.shape[0]
    if n <= k:
        raise ValueError(f"knn_indices needs more than k = {k} points, got {n}")
    x = points.detach()
    d2 = (x * x).sum(1)[:, None] + (x * x).sum(1)[None] - 2.0 * x @ x.T
    # Self is excluded explicitly: coincident points would otherwise tie with it.
    d2.fill_diagonal_(float("inf"))
    return torch.topk(d2, k, dim=1, largest=False, sorted=True).indices


def gather_neighbours(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x: (N, C), idx: (M, k) int64 into x -> (M, k, C): the neighbours' rows."""
    return torch.index_select(x, 0, idx.reshape(-1)).view(*idx.shape, x.shape[-1])


def ppf_attributes(points: torch.Tensor, normals: torch.Tensor, idx: torch.Tensor,
                   length_scale: float) -> torch.Tensor:
    """(N, k, 4) rotation- and translation-invariant attributes of the kNN edges (i, j).

    points: (N, 3) mm; normals: (N, 3) unit, consistently oriented (outward); idx: (N, k)
    from :func:`knn_indices`; length_scale: mm dividing the edge length. Attributes
    (point-pair features, Drost et al. 2010): ‖d‖ / length_scale, n_i · d̂, n_j · d̂, n_i · n_j
    with d = x_j − x_i. A rigid motion of the cloud (with its normals) leaves them unchanged.
    """
    d = gather_neighbours(points, idx) - points[:, None]
    length = d.norm(dim=-1, keepdim=True)
    u = d / length.clamp_min(1e-9)
    ni = normals[:, None].expand_as(d)
    nj = gather_neighbours(normals, idx)
    return torch.cat([length / length_scale, (ni * u).sum(-1, keepdim=True), (nj * u).sum(-1, keepdim=True),
                      (ni * nj).sum(-1, keepdim=True)], -1)


class EdgeConv(nn.Module):
    """One EdgeConv: (N, C_in) features [+ (N, k, A) edge attributes] -> (N, C_out).

    ``h'_i = max_j LeakyReLU((A − B) h_i + B h_j + G g_ij + b)`` over the neighbours j = idx[i].
    in_channels 0 means the layer sees only the edge attributes (a first layer on raw
    geometry).
    """

    def __init__(self, in_channels: int, out_channels: int, attr_channels: int = 0):
        super().__init__()
        self.in_channels, self.attr_channels = in_channels, attr_channels
        if in_channels == 0 and attr_channels == 0:
            raise ValueError("EdgeConv needs point features, edge attributes or both")
        self.centre = nn.Linear(in_channels, out_channels, bias=True) if in_channels else None
        self.neighbour = nn.Linear(in_channels, out_channels, bias=False) if in_channels else None
        self.attr = nn.Linear(attr_channels, out_channels, bias=in_channels == 0) if attr_channels else None
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: torch.Tensor | None, idx: torch.Tensor, attr: torch.Tensor | None = None) -> torch.Tensor:
        """x: (N, C_in) or None when in_channels is 0; idx: (N, k) int64; attr: (N, k, A) or None."""
        e = 0.0
        if self.in_channels:
            b = self.neighbour(x)
            e = (self.centre(x) - b)[:, None] + gather_neighbours(b, idx)
        if self.attr_channels:
            if attr is None:
                raise ValueError("this EdgeConv expects edge attributes")
            e = e + self.attr(attr)
        return self.act(e).amax(dim=1)


class DGCNN(nn.Module):
    """A stack of EdgeConvs; the features of all layers are concatenated and projected.

    widths: output channels of each EdgeConv. in_channels: per-point input features (0: the
    first layer sees only the edge attributes). attr_channels: edge attributes fed to
    every layer (0: none). dynamic: layers after the first rebuild the kNN graph in their
    input feature space (DGCNN's dynamic graph); otherwise every layer uses the spatial graph.
    Output: (N, out_channels), LayerNorm-ed.
    """

    def __init__(self, widths: tuple[int, ...], out_channels: int, k: int, in_channels: int = 0,
                 attr_channels: int = 0, dynamic: bool = False):
        super().__init__()
        self.k, self.dynamic = k, dynamic
        chans = [in_channels, *widths]
        # Edge attributes live on the spatial graph, so a dynamic stack feeds them to its first layer only.
        self.layers = nn.ModuleList(EdgeConv(chans[i], chans[i + 1], attr_channels if i == 0 or not dynamic else 0)
                                    for i in range(len(widths)))
        self.project = nn.Linear(sum(widths), out_channels)
        self.norm = nn.LayerNorm(out_channels)

    def forward(self, x: torch.Tensor | None, idx: torch.Tensor, attr: torch.Tensor | None = None) -> torch.Tensor:
        """x: (N, C_in) or None; idx: (N, k) spatial kNN graph; attr: (N, k, A) on that graph or None."""
        outs = []
        h = x
        for i, layer in enumerate(self.layers):
            if self.dynamic and i > 0:
                h = layer(h, knn_indices(h, self.k))
            else:
                h = layer(h, idx, attr)
            outs.append(h)
        return self.norm(self.project(torch.cat(outs, -1)))
