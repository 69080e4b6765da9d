"""Saving and loading trained fields (``DIR/fields/<name>.pt``): config + weights, no pickled code."""

from __future__ import annotations

from pathlib import Path

import torch

from .siren import ScalarField, Siren, SirenConfig


def save_field(path: str | Path, field: ScalarField, kind: str = "scalar", extra: dict | None = None) -> None:
    import io

    from ..plan import atomic_write_bytes

    if not isinstance(field.net, Siren):
        raise TypeError("only SIREN-backed fields can be saved")
    buf = io.BytesIO()
    torch.save({"kind": kind, "siren": field.net.cfg.to_dict(), "state": field.net.state_dict(),
                "extra": extra or {}}, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_field(path: str | Path, device: str | torch.device = "cpu") -> ScalarField:
    blob = torch.load(Path(path), map_location=device, weights_only=True)
    net = Siren(SirenConfig(**blob["siren"]))
    net.load_state_dict(blob["state"])
    field = ScalarField(net).to(device)
    field.eval()
    field.extra = blob.get("extra", {})
    return field
