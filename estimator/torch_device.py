"""Up-front checks of a torch device: one this torch build cannot run fails at once, before
minutes of work. Imports torch only when a check runs."""

from __future__ import annotations

#: Device types a model can be trained or run on here.
DEVICE_TYPES = ("cpu", "cuda", "mps")


def device_problem(device: str) -> str | None:
    """Why torch cannot run on `device` here ("cpu", "cuda", "cuda:N", "mps"), or None."""
    import torch  # only callers that run torch pay for the import

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        return f"not a torch device (one of {', '.join(DEVICE_TYPES)}, or cuda:N)"
    if dev.type not in DEVICE_TYPES:
        return f"device type {dev.type!r} is not supported (one of {', '.join(DEVICE_TYPES)})"
    if dev.type == "cuda":
        if not torch.backends.cuda.is_built():
            return f"CUDA is not available in this torch build (torch {torch.__version__}); use cpu"
        if not torch.cuda.is_available():
            return "CUDA is not available: this torch build has CUDA but finds no GPU; use cpu"
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            return f"no CUDA device {dev.index} (there are {torch.cuda.device_count()})"
    if dev.type == "mps" and not torch.backends.mps.is_available():
        return "MPS is not available in this torch build or on this machine; use cpu"
    return None


def check_device(device: str, name: str = "device") -> None:
    """Refuse a device `device_problem` finds unusable.

    Raises:
        ValueError: Naming `name`, the value and why.
    """
    why = device_problem(device)
    if why is not None:
        raise ValueError(f"{name} {device!r}: {why}")
