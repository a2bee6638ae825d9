"""Counter-based random numbers: noise as a pure function of ``(key, position)``.

The search must give each root exactly the draws it would get if it were searched alone,
whatever the batch it sits in (a batched search equals B single searches with the same
seeds). A ``torch.Generator`` cannot do that without a Python loop over roots, because its
draws depend on the order they are taken in. A counter-based generator can: the value at
position ``j`` of stream ``key`` is a hash of ``(key, j)``, computed for every root and
every position in one batched integer kernel. torch has no such generator, hence this
module.

The hash is a 32-bit integer finaliser (xor-shift-multiply, constant ``0x45D9F3B``)
applied over two rounds to mix the key and the counter; every product stays below
``2**63`` so int64 arithmetic never overflows. Its quality is plenty for drawing a few
hundred kernel samples per node; it is not a cryptographic or a simulation-grade RNG.

Examples:
    >>> import torch
    >>> from vlar_torchrl.search.counter_rng import stream_key, uniform, normal
    >>> keys = stream_key(torch.tensor([7, 8]), 0, 3)
    >>> u = uniform(keys, (5,))
    >>> u.shape, bool(((u >= 0) & (u < 1)).all())
    (torch.Size([2, 5]), True)
    >>> torch.equal(normal(keys[1:], (5, 2)), normal(keys, (5, 2))[1:])
    True
"""

from __future__ import annotations

import math

import torch

__all__ = ["hash32", "normal", "stream_key", "uniform"]

_MASK = 0xFFFFFFFF
_MULT = 0x45D9F3B


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash of each element of an int64 tensor (values kept in [0, 2**32))."""
    x = x & _MASK
    x = (((x >> 16) ^ x) * _MULT) & _MASK
    x = (((x >> 16) ^ x) * _MULT) & _MASK
    return (x >> 16) ^ x


def stream_key(base: torch.Tensor, *words: int | torch.Tensor) -> torch.Tensor:
    """Fold integers (a seed, a decision index, a depth...) into per-element stream keys.

    ``base`` is an int64 tensor of any shape; each word is an int or an int64 tensor that
    broadcasts with it. The result is an int64 tensor of 32-bit keys.
    """
    key = hash32(torch.as_tensor(base, dtype=torch.int64) ^ 0x2545F491)
    for word in words:
        word = torch.as_tensor(word, dtype=torch.int64, device=key.device)
        key = hash32(key ^ hash32(word + 0x9E3779B9))
    return key


def _bits(keys: torch.Tensor, count: int) -> torch.Tensor:
    """``count`` hashed 32-bit words per key: shape ``[*keys.shape, count]``."""
    counter = torch.arange(count, dtype=torch.int64, device=keys.device)
    return hash32(hash32(keys.unsqueeze(-1) ^ (counter * 0x27D4EB2F & _MASK)) + counter)


def uniform(keys: torch.Tensor, shape: tuple[int, ...], dtype=torch.float32) -> torch.Tensor:
    """Uniform numbers in ``[0, 1)``, ``[*keys.shape, *shape]``; 24 random bits each."""
    count = math.prod(shape)
    words = _bits(keys, count) >> 8  # 24 bits: exact in float32
    return (words.to(dtype) / float(1 << 24)).reshape(*keys.shape, *shape)


def normal(keys: torch.Tensor, shape: tuple[int, ...], dtype=torch.float32) -> torch.Tensor:
    """Standard normal numbers, ``[*keys.shape, *shape]`` (Box-Muller on two uniforms)."""
    count = math.prod(shape)
    words = _bits(keys, 2 * count) >> 8  # 24 bits: exact in float32
    scale = 1.0 / float(1 << 24)
    u1 = (words[..., :count] + 1).to(torch.float32) * scale  # (0, 1]: log is finite
    u2 = words[..., count:].to(torch.float32) * scale
    z = torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * math.pi) * u2)
    return z.to(dtype).reshape(*keys.shape, *shape)
