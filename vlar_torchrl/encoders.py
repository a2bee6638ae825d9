"""The small convolutional image encoder shared by the learned components.

Four stride-2 4x4 convolutions with ELU (DreamerV1's encoder shape), flattened: a 64 px
image becomes 128 x 4 x 4 = 2048 features. It is written here rather than taken from
``torchrl.modules.ConvNet`` so that the feature width is known before the first forward
(no lazy layers): saved weights load without a dummy pass.

Examples:
    >>> import torch
    >>> from vlar_torchrl.encoders import conv_encoder
    >>> encoder, features = conv_encoder(64)
    >>> encoder(torch.zeros(2, 3, 64, 64)).shape, features
    (torch.Size([2, 2048]), 2048)
"""

from __future__ import annotations

from torch import nn

__all__ = ["conv_encoder"]


def conv_encoder(image_size: int, widths: tuple[int, ...] = (32, 64, 64, 128)):
    """``(module, features)``: the encoder of ``[N, 3, image_size, image_size]`` float
    images in [0, 1] and the width of its flat output."""
    layers, channels, side = [], 3, image_size
    for width in widths:
        layers += [nn.Conv2d(channels, width, 4, stride=2, padding=1), nn.ELU()]
        channels = width
        side = (side + 2 - 4) // 2 + 1
    if side < 1:
        raise ValueError(f"image_size {image_size} is too small for {len(widths)} convolutions")
    return nn.Sequential(*layers, nn.Flatten()), channels * side * side
