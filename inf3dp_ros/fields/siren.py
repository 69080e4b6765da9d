"""SIREN network (Sitzmann et al. 2020) and the scalar-field wrapper every field is evaluated through.

``Siren(SirenConfig(width=128, depth=4))`` has ``depth`` linear layers: ``depth - 1`` sine layers of
``width`` units and a linear output layer. The paper's preset is width 256, depth 5, omega_0 = 30.

Gradients come from autograd: a forward-mode Jacobian propagated through the layers (the obvious
"analytic" alternative) is slower on the CPU than autograd's double backward for these widths.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass
class SirenConfig:
    """Network shape of one field."""

    in_features: int = 3
    """Input dimension (3 for spatial fields)."""
    out_features: int = 1
    """Output dimension (1 for scalar fields, 4 for the quaternion field)."""
    width: int = 128
    """Hidden units per sine layer."""
    depth: int = 4
    """Number of linear layers (depth - 1 sine layers plus a linear output layer)."""
    omega0: float = 30.0
    """Frequency of the first layer."""
    omega_hidden: float = 30.0
    """Frequency of the hidden layers."""

    def to_dict(self) -> dict:
        return asdict(self)


class Siren(nn.Module):
    def __init__(self, cfg: SirenConfig):
        super().__init__()
        if cfg.depth < 2 or cfg.width < 1:
            raise ValueError("a SIREN needs depth >= 2 and width >= 1")
        self.cfg = cfg
        dims = [cfg.in_features] + [cfg.width] * (cfg.depth - 1) + [cfg.out_features]
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.omegas = [cfg.omega0] + [cfg.omega_hidden] * (cfg.depth - 2)
        with torch.no_grad():
            for i, lin in enumerate(self.linears):
                fan_in = lin.in_features
                if i == 0:
                    bound = 1.0 / fan_in
                else:
                    w = self.omegas[i - 1] if i - 1 < len(self.omegas) else cfg.omega_hidden
                    bound = math.sqrt(6.0 / fan_in) / w
                lin.weight.uniform_(-bound, bound)
                lin.bias.uniform_(-1.0 / math.sqrt(fan_in), 1.0 / math.sqrt(fan_in))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for lin, w in zip(self.linears[:-1], self.omegas):
            h = torch.sin(w * lin(h))
        return self.linears[-1](h)


class ScalarField(nn.Module):
    """A scalar field on normalised coordinates: ``forward(x) -> (N,)``, with gradient helpers.

    Wraps a :class:`Siren` with one output. Subclasses (analytic fields) override :meth:`forward`.
    """

    def __init__(self, net: nn.Module | None = None):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).reshape(-1)

    def value_and_grad(self, x: torch.Tensor, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """Value (N,) and gradient (N, 3) at ``x``. With ``create_graph`` the result stays differentiable
        (w.r.t. the weights, and w.r.t. ``x`` when ``x`` requires grad)."""
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            y = self.forward(xg)
            (g,) = torch.autograd.grad(y.sum(), xg, create_graph=create_graph)
        if not create_graph:
            y, g = y.detach(), g.detach()
        return y, g

    def grad(self, x: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        return self.value_and_grad(x, create_graph)[1]

    def hessian(self, x: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
        """Hessian (N, 3, 3) by autograd (second derivatives); ``x`` is treated as a leaf."""
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            _, g = self.value_and_grad(xg, create_graph=True)
            rows = [torch.autograd.grad(g[:, k].sum(), xg, create_graph=create_graph, retain_graph=True)[0]
                    for k in range(g.shape[1])]
        H = torch.stack(rows, dim=1)
        return H if create_graph else H.detach()
