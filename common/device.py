"""One device resolver for every layer (the CLI's ``--device`` and the API's ``device=``)."""

from __future__ import annotations

import torch

from stylespeaker.common.errors import InputError

#: what ``--device`` accepts besides ``cuda:N``
DEVICE_CHOICES = ("auto", "cpu", "cuda")


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` → ``cuda`` when CUDA is available, else ``cpu``; ``cpu``, ``cuda`` and
    ``cuda:N`` as given (case-insensitive); a :class:`torch.device` passes through.

    Raises:
        InputError: (``--device``) an unknown name, or CUDA asked for but absent.
    """
    if isinstance(device, torch.device):
        return device
    d = str(device).strip().lower()
    if d == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if d not in ("cpu", "cuda") and not (d.startswith("cuda:") and d[5:].isdigit()):
        raise InputError("--device", f"unknown device {device!r} (use auto, cpu or cuda)")
    if d.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError("--device", "CUDA is not available on this machine")
        if ":" in d and int(d[5:]) >= torch.cuda.device_count():
            raise InputError("--device", f"{device!r}: this machine has "
                                         f"{torch.cuda.device_count()} CUDA device(s)")
    return torch.device(d)


__all__ = ["DEVICE_CHOICES", "resolve_device"]
