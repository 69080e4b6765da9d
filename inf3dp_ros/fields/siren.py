"""SIREN network (Sitzmann et al. 2020) and the scalar-field wrapper every field is evaluated through.

``Siren(SirenConfig(width=128, depth=4))`` has ``depth`` linear layers: ``depth - 1`` sine layers of
``width`` units and a linear output layer. The paper's preset is width 256, depth 5, omega_0 = 30.

Input gradients are analytic (:meth:`Siren.value_and_input_grad`): the chain rule written out layer by layer,
backwards, with each layer's cosine computed in the forward pass next to its sine (:class:`SinCos`), so a loss on
∇φ is differentiated w.r.t. the weights by one ordinary backward pass, without autograd's double backward (which
recomputes every layer's cosine and sine). A forward-mode Jacobian propagated through the layers is slower on
the CPU than either for these widths.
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


class SinCos(torch.autograd.Function):
    """``(sin z, cos z)`` with a backward that reuses both (no transcendental recomputed); differentiable
    again, since its backward is written in differentiable operations on the saved outputs."""

    @staticmethod
    def forward(ctx, z: torch.Tensor):
        s, c = torch.sin(z), torch.cos(z)
        ctx.save_for_backward(s, c)
        return s, c

    @staticmethod
    def backward(ctx, gs: torch.Tensor | None, gc: torch.Tensor | None):
        s, c = ctx.saved_tensors
        if gs is None:
            return -gc * s
        return gs * c if gc is None else gs * c - gc * s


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
            # sin(w (W h + b)) with w folded into the (small) weights, not multiplied into the (N, width)
            # activations: the same function and gradients, two fewer passes over the activations per layer
            h = torch.sin(nn.functional.linear(h, lin.weight * w, lin.bias * w))
        return self.linears[-1](h)

    def value_and_input_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Output (N, 1) and its gradient w.r.t. ``x`` (N, in_features), for one output (``out_features`` 1),
        as ordinary differentiable tensors: a loss on either is differentiated w.r.t. the weights (and ``x``) by
        one backward pass."""
        if self.cfg.out_features != 1:
            raise ValueError("value_and_input_grad needs a single output")
        h, layers = x, []
        for lin, w in zip(self.linears[:-1], self.omegas):
            wl = lin.weight * w
            h, c = SinCos.apply(nn.functional.linear(h, wl, lin.bias * w))
            layers.append((wl, c))
        y = self.linears[-1](h)
        g = self.linears[-1].weight  # (1, width): d y / d h of the last sine layer, for every point
        for wl, c in reversed(layers):
            g = (g * c) @ wl  # through sin(W h + b): diag(cos) then W^T
        return y, g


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
        if self._analytic_grad():
            with torch.set_grad_enabled(create_graph):
                y, g = self.net.value_and_input_grad(x)
            y = y.reshape(-1)
            return (y, g) if create_graph else (y.detach(), g.detach())
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().requires_grad_(True)
            y = self.forward(xg)
            (g,) = torch.autograd.grad(y.sum(), xg, create_graph=create_graph)
        if not create_graph:
            y, g = y.detach(), g.detach()
        return y, g

    def _analytic_grad(self) -> bool:
        """A plain SIREN field (not a subclass with its own ``forward``): its gradient is analytic."""
        return (type(self).forward is ScalarField.forward and isinstance(self.net, Siren)
                and self.net.cfg.out_features == 1)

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
