"""Guidance-field loss terms and a short training run on an analytic SDF."""

import numpy as np
import pytest
import torch

from inf3dp_ros.fields.analytic import SphereSDF
from inf3dp_ros.fields.config import GuidanceConfig
from inf3dp_ros.fields.guidance import GuidanceData, guidance_metrics, support_free_sigmoid, train_guidance, upward_term
from inf3dp_ros.fields.siren import SirenConfig


def test_upward_term_penalises_only_downward_gradients():
    g = torch.tensor([[0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [0.0, 3.0, -3.0], [0.0, 0.0, -0.5]])
    u = upward_term(g)
    assert u[0] == 0 and u[1] == 0
    assert u[2] == pytest.approx(0.5, abs=1e-6)  # (cos 45 deg)^2
    assert u[3] == pytest.approx(1.0, abs=1e-6)


def test_support_free_sigmoid_is_sign_free():
    n = torch.tensor([[0.0, 0.0, 1.0]])
    up, down = (torch.tensor([[0.0, 0.0, s]]) for s in (1.0, -1.0))
    a = support_free_sigmoid(up, n, np.sin(np.radians(40)), 30.0)
    b = support_free_sigmoid(down, n, np.sin(np.radians(40)), 30.0)
    c = support_free_sigmoid(torch.tensor([[1.0, 0.0, 0.0]]), n, np.sin(np.radians(40)), 30.0)
    assert torch.allclose(a, b) and a > 0.99 and c < 0.01


def _without_and_with(sdf, data, term: str, history_key: str, **steps):
    """Guidance metrics of a small g trained with the weight ``term`` at 0 and at its default."""
    out = []
    for w in (0.0, getattr(GuidanceConfig(), term)):
        torch.manual_seed(0)
        cfg = GuidanceConfig(net=SirenConfig(width=32, depth=3, omega0=3.0), batch=1000, lr=1e-3, **steps,
                             **{term: w})
        g, hist = train_guidance(sdf, data, cfg, "cpu")
        assert (history_key in hist) == (w > 0)
        out.append(guidance_metrics(g, data, cfg))
    return out


def test_upward_term_keeps_the_gradient_pointing_up_on_a_sphere():
    """The support-free term is sign-free: without the upward term most of a sphere's g decreases upwards
    (measured: 91 % of the samples); with it, ∇g points up."""
    torch.manual_seed(0)
    sdf = SphereSDF(center=(0.0, 0.0, 0.0), radius=0.6)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(3000, 3))
    surf = 0.6 * d / np.linalg.norm(d, axis=1, keepdims=True)
    inter = rng.uniform(-0.6, 0.6, size=(6000, 3))
    inter = inter[np.linalg.norm(inter, axis=1) < 0.55][:2000]
    data = GuidanceData.build(sdf, surf, inter, base_z_n=-0.5, device="cpu")
    off, on = _without_and_with(sdf, data, "w_upward", "stage1/upward", height_steps=60, warmup_steps=30,
                                stage1_steps=60, stage2_steps=60)
    assert on["downward_fraction"] < 0.05 < 0.5 < off["downward_fraction"]
    assert on["support_free_ratio"] > 0.8 and on["base_alignment_mean_cos"] > 0.9


class _TableSDF(torch.nn.Module):
    """Two legs under a slab (normalised units): the slab's middle is reached from the platform only through
    the legs."""

    def forward(self, x):
        def box(c, hw):
            q = (x - torch.tensor(c, dtype=x.dtype)).abs() - torch.tensor(hw, dtype=x.dtype)
            return ((q.clamp_min(0) ** 2).sum(-1) + 1e-8).sqrt() + q.max(-1).values.clamp_max(0) - 0.04  # rounded

        legs = torch.minimum(box([-0.6, 0, -0.5], [0.12, 0.12, 0.5]), box([0.6, 0, -0.5], [0.12, 0.12, 0.5]))
        return torch.minimum(legs, box([0, 0, 0.15], [0.8, 0.25, 0.15]))


def test_growth_term_makes_the_layers_grow_from_the_base_through_the_part():
    """With the growth term, ∇g no longer points back towards the base through the part (the sign-free
    support-free and curvature terms alone leave much of the slab of a table growing towards its legs)."""
    from inf3dp_ros.fields.siren import ScalarField

    class Table(ScalarField):
        def __init__(self):
            super().__init__()
            self.f = _TableSDF()

        def forward(self, x):
            return self.f(x)

    sdf = Table()
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.95, 0.95, (400_000, 3)).astype(np.float32)
    with torch.no_grad():
        phi = sdf(torch.as_tensor(x)).numpy()
    surf = x[np.abs(phi) < 0.004][:3000]
    _, gsur = sdf.value_and_grad(torch.as_tensor(surf))
    surf = surf - (phi[np.abs(phi) < 0.004][:3000, None] * gsur.detach().numpy())  # onto the surface
    inter = x[phi < -0.02][:3000]
    data = GuidanceData.build(sdf, surf, inter, base_z_n=-0.9, device="cpu", grow_res=64)
    off, on = _without_and_with(sdf, data, "w_grow", "stage2/grow", height_steps=60, warmup_steps=60,
                                stage1_steps=100, stage2_steps=200)
    on, off = on["against_growth_fraction"], off["against_growth_fraction"]
    assert on < 0.05 and on < 0.5 * off, (on, off)
