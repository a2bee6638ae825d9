"""Checks of what the user gives, with messages that name the problem and the fix.

Examples:
    >>> import torch
    >>> from vlar_torchrl.checks import check_device, state_dtype_message
    >>> check_device("cpu")
    device(type='cpu')
    >>> print(state_dtype_message("sim_state", torch.float32, torch.float64, "SimulatorWorldModel"))
    ... # doctest: +ELLIPSIS
    the env writes 'sim_state' as torch.float32, but ... sim_state must stay float64 ...
"""

from __future__ import annotations

import torch

__all__ = ["check_device", "state_dtype_message"]


def state_dtype_message(key: str, got, want, model: str, where: str = "the env") -> str:
    """The error for a world-model state entry whose dtype a transform changed."""
    text = (
        f"{where} writes {key!r} as {got}, but the world model {model} reads it as {want}: "
        f"a dtype transform on the env (DoubleToFloat, DTypeCastTransform) converted it"
    )
    if key == "sim_state":
        return (
            f"{text}. sim_state must stay float64 (the exact simulator state, restored "
            "bit for bit): exclude it from DoubleToFloat's in_keys (DoubleToFloat(in_keys="
            "[...]) listing only the entries to convert), or drop the transform"
        )
    return f"{text}; exclude {key!r} from the transform's in_keys"


def check_device(device, what: str = "the model") -> torch.device | None:
    """``torch.device(device)``, or a ``ValueError`` naming ``what`` asked for it, the
    device, and the fix, where ``device`` is not a device name or this machine lacks it
    (``"cuda"`` without a usable GPU, ``"cuda:3"`` on a machine with 1, ``"mps"`` off a
    Mac): torch's own errors come later, deep inside, and do not say which option set it.
    ``None`` (the caller's default) is returned as is.
    """
    if device is None:
        return None
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as err:
        raise ValueError(
            f"{what}: {device!r} is not a device name ({err}); use 'cpu', 'cuda' or 'cuda:N'"
        ) from None
    fix = 'pass device=\'cpu\' (--device cpu, or "device": "cpu" in the JSON options)'
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = (
                "this torch is built without CUDA"
                if torch.version.cuda is None
                else "torch.cuda.is_available() is False: no GPU or no driver"
            )
            raise ValueError(
                f"{what} was given device {str(dev)!r}, but this machine has no usable CUDA "
                f"GPU ({why}); {fix}, or run on a machine with a GPU"
            )
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(
                f"{what} was given device {str(dev)!r}, but this machine has {count} CUDA "
                f"GPU(s) (cuda:0 to cuda:{count - 1}); pass one of them, or {fix[5:]}"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(
            f"{what} was given device 'mps', but Apple's MPS backend is not available on "
            f"this machine; {fix}"
        )
    return dev
