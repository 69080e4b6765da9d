"""Saving and loading trained fields (``DIR/fields/<name>.pt``): config + weights, no pickled code."""

from __future__ import annotations

from pathlib import Path

import torch

from .siren import ScalarField, Siren, SirenConfig


def save_field(path: str | Path, field: ScalarField, kind: str = "scalar", extra: dict | None = None) -> None:
    import io

    from ..planfiles import atomic_write_bytes

    if not isinstance(field.net, Siren):
        raise TypeError("only SIREN-backed fields can be saved")
    buf = io.BytesIO()
    torch.save({"kind": kind, "siren": field.net.cfg.to_dict(), "state": field.net.state_dict(),
                "extra": extra or {}}, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def load_field(path: str | Path, device: str | torch.device = "cpu") -> ScalarField:
    """The field saved in ``path``; a PlanError naming the file (and the command that rewrites it) when it is
    truncated, corrupt, not a field or holds non-finite weights."""
    import math

    from ..errors import PlanError
    from ..planfiles import damaged

    path = Path(path)
    try:
        if path.stat().st_size == 0:
            raise damaged(path, "it is empty (0 bytes)")
    except OSError as e:
        raise PlanError(f"cannot read {path} ({e.strerror or e})") from None
    try:
        blob = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types (OSError, RuntimeError, pickle errors)
        raise damaged(path, f"it cannot be read (truncated or corrupt: {type(e).__name__}: {e})") from None
    if not isinstance(blob, dict) or not isinstance(blob.get("siren"), dict) or not isinstance(blob.get("state"), dict):
        raise damaged(path, "it is not a saved field (no 'siren' configuration and 'state' weights)")
    try:
        net = Siren(SirenConfig(**blob["siren"]))
        net.load_state_dict(blob["state"])
    except (TypeError, ValueError, RuntimeError, KeyError) as e:
        raise damaged(path, f"its network does not match its configuration ({type(e).__name__}: {e})") from None
    for name, t in net.state_dict().items():
        if not bool(torch.isfinite(t).all()):
            raise damaged(path, f"its weights '{name}' contain NaN or infinite values")
    field = ScalarField(net).to(device)
    field.eval()
    extra = blob.get("extra", {})
    field.extra = extra if isinstance(extra, dict) else {}
    for k, v in field.extra.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise damaged(path, f"its '{k}' = {v} is not finite")
    return field
