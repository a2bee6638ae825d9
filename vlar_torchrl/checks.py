"""Checks of what the user gives, with messages that name the problem and the fix.

Examples:
    >>> import torch
    >>> from vlar_torchrl.checks import check_device, image_as_float, state_dtype_message
    >>> check_device("cpu")
    device(type='cpu')
    >>> image_as_float(torch.full((3, 4, 4), 255, dtype=torch.uint8)).max().item()
    1.0
    >>> image_as_float(torch.zeros(4, 3, 4))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: ('observation', 'image') must be [*batch, 3, H, W] images, got (4, 3, 4): ...
    >>> print(state_dtype_message("sim_state", torch.float32, torch.float64, "SimulatorWorldModel"))
    ... # doctest: +ELLIPSIS
    the env writes 'sim_state' as torch.float32, but ... sim_state must stay float64 ...
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

__all__ = [
    "check_device",
    "check_image",
    "check_writable_folder",
    "image_as_float",
    "state_dtype_message",
]


def check_image(image: torch.Tensor, what: str = "('observation', 'image')") -> torch.Tensor:
    """``image`` if it is channels-first ``[*batch, 3, H, W]`` (uint8, or float in
    ``[0, 1]``), else a ``ValueError`` that names the likely cause.

    The project's envs already give channels-first uint8 frames. TorchRL's
    ``ToTensorImage`` assumes channels-last input and permutes the last three dimensions
    anyway, so on these frames it yields ``[*batch, H, 3, W]``; with
    ``shape_tolerant=True`` it only converts the dtype (float in ``[0, 1]``), which every
    image reader here accepts.
    """
    if image.dim() >= 3 and image.shape[-3] == 3:
        return image
    hint = ""
    if image.dim() >= 3 and 3 in tuple(image.shape[-2:]):
        hint = (
            ": the frames look permuted, as TorchRL's ToTensorImage does to frames that are "
            "already channels-first; pass ToTensorImage(..., shape_tolerant=True), or drop "
            "it (the env's frames are channels-first uint8 already)"
        )
    raise ValueError(f"{what} must be [*batch, 3, H, W] images, got {tuple(image.shape)}{hint}")


def image_as_float(image: torch.Tensor, what: str = "('observation', 'image')") -> torch.Tensor:
    """Channels-first frames as float in ``[0, 1]``: uint8 divided by 255, float as is."""
    check_image(image, what)
    return image.float() / 255.0 if image.dtype == torch.uint8 else image.float()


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


def check_writable_folder(folder, option: str = "--out") -> None:
    """A ``ValueError`` naming ``option``, the folder and the fix where ``folder`` cannot be
    made or written (no permission, a read-only file system, a file in its way), found
    before anything is written: the nearest existing folder on its path is probed with an
    empty folder made and removed at once (the permission bits do not tell for root or
    for a read-only mount); nothing is left behind."""
    folder = Path(folder)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(
            f"{option} {folder}: {existing} is a file, not a folder; choose another {option}"
        )
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".vlar-write-check-", dir=existing))
    except OSError as err:
        raise ValueError(
            f"{option} {folder}: cannot write into {existing} ({err.strerror or err}); "
            f"choose a folder you can write to, or fix its permissions"
        ) from None
