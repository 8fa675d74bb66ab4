"""Plain per-model references built only from torch.nn (no batchfield code)."""

from __future__ import annotations

import torch
from torch import nn


def linear_from(weight: torch.Tensor, bias: torch.Tensor | None) -> nn.Linear:
    out_f, in_f = weight.shape
    layer = nn.Linear(in_f, out_f, bias=bias is not None, dtype=weight.dtype, device=weight.device)
    with torch.no_grad():
        layer.weight.copy_(weight)
        if bias is not None:
            layer.bias.copy_(bias)
    return layer


class ReferenceMLP(nn.Module):
    """The MLP of batchfield.nn.StackedMLP written with nn.Linear and torch.cat."""

    def __init__(
        self, params: dict[str, torch.Tensor], num_layers: int, skip_layers, has_head: bool
    ):
        super().__init__()
        self.layers = nn.ModuleList(
            linear_from(params[f"layers.{i}.weight"], params.get(f"layers.{i}.bias"))
            for i in range(num_layers)
        )
        self.head = (
            linear_from(params["head.weight"], params.get("head.bias")) if has_head else None
        )
        self.skips = tuple(skip_layers)

    def forward(self, x):
        h = x
        for i, layer in enumerate(self.layers):
            inp = torch.cat([h, x], -1) if i in self.skips else h
            h = torch.relu(layer(inp))
        return self.head(h) if self.head is not None else h
