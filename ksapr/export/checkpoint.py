"""Checkpoint loading: plain or nested state dicts, ``module.`` prefixes, strict key/shape checks."""

from __future__ import annotations

from pathlib import Path

from ksapr.errors import ModelExportError


def load_checkpoint(path: str) -> dict:
    """A plain state dict, or one nested under state_dict / model_state_dict / model; a
    ``module.`` (DataParallel) prefix is stripped."""
    import torch

    p = Path(path)
    if not p.exists():
        raise ModelExportError(f"{p}: no such checkpoint file")
    if not p.is_file():
        raise ModelExportError(f"{p}: is not a regular file (a folder, FIFO or device); expected a checkpoint")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle errors of many kinds
        raise ModelExportError(
            f"{p}: cannot load as a torch checkpoint ({type(e).__name__}: {str(e)[:200]}); "
            "save a plain state_dict with torch.save(model.state_dict(), path)"
        ) from None
    for key in ("state_dict", "model_state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not all(hasattr(v, "shape") for v in obj.values()):
        raise ModelExportError(f"{p}: does not contain a state dict of tensors")
    if obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module.") :]: v for k, v in obj.items()}
    return obj


def load_weights(net, state: dict, source: str) -> None:
    """``net.load_state_dict(state, strict=True)`` with a message listing every misfit."""
    own = net.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)):
            if items:
                parts.append(f"{len(items)} {label}: " + ", ".join(items[:8]) + (" …" if len(items) > 8 else ""))
        raise ModelExportError(f"{source}: checkpoint does not fit the architecture — " + "; ".join(parts))
    net.load_state_dict(state, strict=True)
