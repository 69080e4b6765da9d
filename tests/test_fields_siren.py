"""The SIREN computes sin(ω (W x + b)) per sine layer; the host allocator keeps a training loop from faulting
its activations' pages in again at every step."""

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig


def test_siren_layers_are_sine_of_scaled_affine_maps():
    torch.manual_seed(0)
    net = Siren(SirenConfig(width=16, depth=4, omega0=60.0, omega_hidden=30.0))
    x = torch.rand(50, 3, dtype=torch.float64) * 2 - 1
    net = net.double()
    h = x
    for lin, w in zip(net.linears[:-1], (60.0, 30.0, 30.0)):
        h = torch.sin(w * (h @ lin.weight.T + lin.bias))
    ref = h @ net.linears[-1].weight.T + net.linears[-1].bias
    assert torch.allclose(net(x), ref, atol=1e-12)
    # and the input gradient agrees with a finite difference
    f = ScalarField(net)
    _, g = f.value_and_grad(x)
    e = 1e-6
    fd = torch.stack([(f(x + e * d) - f(x - e * d)) / (2 * e) for d in torch.eye(3, dtype=torch.float64)], 1)
    assert torch.allclose(g, fd, atol=1e-5)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_keeps_training_steps_from_page_faulting():
    code = textwrap.dedent("""
        import resource, sys, torch
        from inf3dp_ros.device import pick_device
        pick_device("cpu")
        from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig
        torch.set_num_threads(1)
        f = ScalarField(Siren(SirenConfig(width=128, depth=4)))
        opt = torch.optim.Adam(f.parameters(), 1e-3)
        x = torch.rand(10000, 3)
        def step():
            loss = f(x).abs().mean(); opt.zero_grad(); loss.backward(); opt.step()
        for _ in range(5):
            step()
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(20):
            step()
        print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20)
    """)
    env_off = {"MALLOC_TRIM_THRESHOLD_": "131072"}  # a user's own setting wins: the glibc behaviour
    tuned = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                 env=dict(os.environ)).stdout)
    untuned = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                   env={**os.environ, **env_off}).stdout)
    # the pages of a step's activations stay mapped (with glibc's defaults they fault in again every step)
    assert untuned > 5 * max(tuned, 10), (tuned, untuned)


def test_analytic_input_gradient_matches_autograd_and_trains_the_same():
    torch.manual_seed(1)
    f = ScalarField(Siren(SirenConfig(width=32, depth=4, omega0=30.0))).double()
    x = (torch.rand(200, 3, dtype=torch.float64) * 2 - 1).requires_grad_(True)
    y, g = f.value_and_grad(x, create_graph=True)
    y_ref = f(x)
    (g_ref,) = torch.autograd.grad(y_ref.sum(), x, create_graph=True)
    assert torch.allclose(y, y_ref, atol=1e-12) and torch.allclose(g, g_ref, atol=1e-10)
    # a loss on the gradient: the same weight gradients as autograd's double backward
    loss, loss_ref = ((g.norm(dim=-1) - 1) ** 2).mean(), ((g_ref.norm(dim=-1) - 1) ** 2).mean()
    params = list(f.parameters())  # the output bias does not enter the gradient: a zero
    gw = torch.autograd.grad(loss, params, retain_graph=True, materialize_grads=True)
    gw_ref = torch.autograd.grad(loss_ref, params, retain_graph=True, materialize_grads=True)
    assert all(torch.allclose(a, b, atol=1e-9) for a, b in zip(gw, gw_ref))
    # and second derivatives through it (the Hessian helper) agree with autograd's
    H = f.hessian(x.detach()[:20])
    H_ref = torch.stack([torch.stack([torch.autograd.grad(g_ref[i, k], x, retain_graph=True)[0][i]
                                      for k in range(3)]) for i in range(20)])
    assert torch.allclose(H, H_ref, atol=1e-8)
    # without create_graph: detached values, no graph kept
    y2, g2 = f.value_and_grad(x.detach())
    assert not y2.requires_grad and not g2.requires_grad and torch.allclose(g2, g_ref.detach(), atol=1e-10)
