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
    out = {}
    for wu in (0.0, GuidanceConfig().w_upward):
        torch.manual_seed(0)
        cfg = GuidanceConfig(net=SirenConfig(width=32, depth=3, omega0=3.0), height_steps=60, warmup_steps=30,
                             stage1_steps=60, stage2_steps=60, batch=1000, lr=1e-3, w_upward=wu)
        g, hist = train_guidance(sdf, data, cfg, "cpu")
        out[wu] = guidance_metrics(g, data, cfg)
        assert ("stage1/upward" in hist) == (wu > 0)
    on = out[GuidanceConfig().w_upward]
    assert on["downward_fraction"] < 0.05 < 0.5 < out[0.0]["downward_fraction"]
    assert on["support_free_ratio"] > 0.8 and on["base_alignment_mean_cos"] > 0.9
