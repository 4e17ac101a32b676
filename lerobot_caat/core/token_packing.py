"""Packing of kept tactile tokens: a batch carries only as many tactile tokens as its sample with the most.

With ``masked_tactile_tokens="drop"`` a masked token is no attention key anywhere, so no other token's
state depends on it and its own state is never read: removing it from the sequence changes nothing but the
cost. :func:`pack_kept_tokens` moves each sample's kept tokens to the front (their order kept) and cuts the
batch to the largest kept count K; samples with fewer kept tokens are padded with ignored keys. Encoder and
readout cost then scale with the keep ratio instead of the sensor resolution (on LiftBottle-v0 about a
quarter of the tokens are kept).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class PackedTokens:
    """Tactile tokens after :func:`pack_kept_tokens`."""

    # One packed tensor per input, (B, K, ...) in the inputs' order.
    values: tuple[Tensor, ...]
    # (B, K) True for padding (a sample with fewer than K kept tokens); None when no sample is padded
    # (then no key padding mask is needed and attention keeps its fast paths, e.g. at batch 1).
    ignored_keys: Tensor | None
    # K, the largest kept count (0 when nothing in the batch is kept: the tactile group is empty).
    width: int


def pack_kept_tokens(keep: Tensor, *values: Tensor) -> PackedTokens:
    """Each sample's kept tokens first, cut to the batch's largest kept count.

    Args:
        keep: (B, L) bool, True for tokens to carry.
        values: (B, L, ...) tensors (e.g. tokens, their positions; expand shared ones).
    Returns:
        :class:`PackedTokens`. Costs one host sync (the kept counts decide K).
    """
    bsz, length = keep.shape
    counts = keep.sum(dim=1)
    low, width = (int(v) for v in torch.stack([counts.min(), counts.max()]).tolist())
    if width == length:
        # Some sample keeps every token: the layout stays, the others' masked tokens become padding.
        return PackedTokens(values=values, ignored_keys=~keep if low < width else None, width=width)
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :width]
    packed = []
    for value in values:
        if value.shape[:2] != keep.shape:
            raise ValueError(
                f"values to pack must be (B, L, ...) = {tuple(keep.shape)}, got {tuple(value.shape)}."
            )
        index = order.reshape(bsz, width, *([1] * (value.ndim - 2))).expand(-1, -1, *value.shape[2:])
        packed.append(value.gather(1, index))
    ignored = None
    if low < width:
        ignored = torch.arange(width, device=keep.device).unsqueeze(0) >= counts.unsqueeze(1)
    return PackedTokens(values=tuple(packed), ignored_keys=ignored, width=width)


def tactile_sequence(
    tokens: Tensor, positions: Tensor | None, ignored: Tensor | None, pack: bool
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """The tactile group as a backbone places it in its sequence.

    Args:
        tokens: (B, L, D) tactile tokens; positions: (B, L, D) or (1, L, D) (or None when the backbone added
            them to the tokens already); ignored: (B, L) True for keys to ignore (dropped masked tokens), or
            None when every token is a key.
        pack: carry only the kept tokens (:func:`pack_kept_tokens`; config ``pack_kept_tactile_tokens``).
    Returns:
        tokens (B, K, D), positions (B, K, D) / as given when not packed, ignored keys (B, K) or None.
    """
    if ignored is None or not pack:
        return tokens, positions, ignored
    values = (tokens,) if positions is None else (tokens, positions.expand_as(tokens))
    packed = pack_kept_tokens(~ignored, *values)
    return packed.values[0], (None if positions is None else packed.values[1]), packed.ignored_keys
