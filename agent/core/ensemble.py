"""Vectorised ensembles of small MLPs: one batched matmul runs every member at once."""

from __future__ import annotations

import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn

ACTIVATIONS = {"silu": nn.SiLU, "mish": nn.Mish, "relu": nn.ReLU, "elu": nn.ELU}


class EnsembleLinear(nn.Module):
    """K independent linear layers. (K, B, in), or (B, in) shared by all -> (K, B, out)."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.members = members
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            # One GEMM against all members' weights side by side beats K broadcast matmuls.
            k, n_in, n_out = self.weight.shape
            flat_w = self.weight.permute(1, 0, 2).reshape(n_in, k * n_out)
            flat_b = self.bias.reshape(k * n_out)
            return torch.addmm(flat_b, x, flat_w).view(x.shape[0], k, n_out).transpose(0, 1)
        assert x.shape[0] == self.members, f"expected {self.members} members, got {x.shape}"
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """K MLPs: Linear → LayerNorm → activation, repeated; plain linear output layer.

    forward: (B, in) or (K, B, in) -> (K, B, out).
    """

    def __init__(
        self,
        members: int,
        in_features: int,
        hidden: int,
        out_features: int,
        layers: int = 2,
        activation: str = "silu",
    ) -> None:
        super().__init__()
        self.members = members
        sizes = [in_features] + [hidden] * layers
        self.hidden = nn.ModuleList(
            EnsembleLinear(members, a, b) for a, b in itertools.pairwise(sizes)
        )
        self.act = ACTIVATIONS[activation]()
        self.out = EnsembleLinear(members, hidden, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = self.act(F.layer_norm(layer(x), (layer.weight.shape[-1],)))
        return self.out(x)


def mlp(
    in_features: int, hidden: int, out_features: int, layers: int, activation: str
) -> nn.Module:
    """A single MLP with the same layout as `EnsembleMLP`."""
    modules: list[nn.Module] = []
    size = in_features
    for _ in range(layers):
        modules += [nn.Linear(size, hidden), nn.LayerNorm(hidden), ACTIVATIONS[activation]()]
        size = hidden
    modules.append(nn.Linear(size, out_features))
    return nn.Sequential(*modules)


class SimNorm(nn.Module):
    """Simplicial normalisation (TD-MPC2): softmax over groups of `group` latent dims."""

    def __init__(self, group: int = 8) -> None:
        super().__init__()
        self.group = group

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        groups = x.reshape(*shape[:-1], -1, self.group)
        # Written out: CPU softmax over a last dim of 8 is several times slower than this.
        e = (groups - groups.amax(dim=-1, keepdim=True)).exp()
        return (e / e.sum(dim=-1, keepdim=True)).view(shape)
