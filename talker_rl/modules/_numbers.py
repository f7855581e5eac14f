"""Value-aware embeddings of number tokens, so a small policy trained from scratch can read coordinates.

A caption says where things are with integers: ``"the red cube is at (40,52),
depth 0.50"``. The packaged tokenizer keeps every integer below 100 as one
token, but a randomly initialised embedding table gives ``"40"`` and ``"41"``
unrelated vectors, so the policy must learn each of a hundred numbers'
meanings separately from a few thousand demo steps. :class:`NumberEmbedding`
adds to every number token's embedding a learned linear map of a fixed code of
its value (the value itself and sines and cosines of it at a few
frequencies, as the Fourier features of Tancik et al. 2020), so that nearby
numbers start nearby and a linear read-out of the value exists from step 0.
Non-number tokens get zero (their embedding is unchanged). The value is the
token's own digits (``"50"`` after ``"0."`` is 50): context tells the scale.
"""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["NumberEmbedding", "number_token_values"]


def number_token_values(tokenizer, *, max_digits: int = 3) -> torch.Tensor:
    """The integer value of every token id that is a plain number, NaN for the others: ``[vocab]``.

    A token is a number when, without the byte-level space marker ``"Ġ"`` (or
    SentencePiece's ``"▁"``), it is 1 to ``max_digits`` ASCII digits.

    Examples:
        >>> from talker_rl.modules import load_default_tokenizer
        >>> tok = load_default_tokenizer()
        >>> values = number_token_values(tok)
        >>> [float(values[i]) for i in tok("at (40,7)")["input_ids"]]  # 'at', ' (', '40', ',', '7', ')'
        [nan, nan, 40.0, nan, 7.0, nan]
    """
    size = max(len(tokenizer), max(tokenizer.get_vocab().values()) + 1)
    values = torch.full((size,), float("nan"))
    for token, index in tokenizer.get_vocab().items():
        text = token.lstrip("Ġ▁")
        if 1 <= len(text) <= max_digits and text.isascii() and text.isdigit():
            values[index] = float(int(text))
    return values


class NumberEmbedding(nn.Module):
    """Embedding offsets of number tokens from their values (see the module docstring).

    Args:
        token_values (Tensor): ``[vocab]`` value of each token id, NaN for non-numbers
            (:func:`number_token_values`).
        hidden_size (int): embedding width.

    Keyword Args:
        num_frequencies (int): sine/cosine pairs of the value code. Defaults to 8.
        scale (float): values are divided by it before coding (100: pixel
            coordinates and two-digit depths map to [0, 1]). Defaults to 100.

    Raises:
        ValueError: for a non-1-D ``token_values``, ``num_frequencies < 1`` or ``scale <= 0``.

    Examples:
        >>> values = torch.tensor([float("nan"), 3.0, 4.0])
        >>> emb = NumberEmbedding(values, 8, num_frequencies=2)
        >>> out = emb(torch.tensor([[0, 1, 2]]))
        >>> out.shape, bool((out[0, 0] == 0).all()), bool((out[0, 1] != out[0, 2]).any())
        (torch.Size([1, 3, 8]), True, True)
    """

    def __init__(self, token_values: torch.Tensor, hidden_size: int, *, num_frequencies: int = 8, scale: float = 100.0):
        super().__init__()
        token_values = torch.as_tensor(token_values, dtype=torch.float32)
        if token_values.ndim != 1:
            raise ValueError(f"token_values must be 1-D [vocab], got shape {tuple(token_values.shape)}.")
        if int(num_frequencies) < 1 or not float(scale) > 0:
            raise ValueError(f"need num_frequencies >= 1 and scale > 0, got {num_frequencies} and {scale}.")
        self.num_frequencies = int(num_frequencies)
        self.scale = float(scale)
        is_number = ~torch.isnan(token_values)
        self.register_buffer("is_number", is_number, persistent=False)
        self.register_buffer("values", torch.nan_to_num(token_values) / self.scale, persistent=False)
        # octave-spaced frequencies: the lowest one spans the whole range once
        self.register_buffer(
            "frequencies", math.pi * 2.0 ** torch.arange(self.num_frequencies, dtype=torch.float32), persistent=False
        )
        self.proj = nn.Linear(1 + 2 * self.num_frequencies, int(hidden_size))
        nn.init.normal_(self.proj.weight, std=0.02)
        nn.init.zeros_(self.proj.bias)

    def resize(self, token_values: torch.Tensor) -> None:
        """Take a new value table (the vocabulary grew); the learned map is kept."""
        token_values = torch.as_tensor(token_values, dtype=torch.float32, device=self.values.device)
        self.is_number = ~torch.isnan(token_values)
        self.values = torch.nan_to_num(token_values) / self.scale

    def code(self, values: torch.Tensor) -> torch.Tensor:
        """The fixed value code ``[..., 1 + 2F]`` of scaled values ``[...]``."""
        angles = values.unsqueeze(-1) * self.frequencies
        return torch.cat([values.unsqueeze(-1), angles.sin(), angles.cos()], dim=-1)

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        """Offsets ``[..., hidden_size]`` for token ids ``[...]`` (zero for non-number tokens and ids beyond the table)."""
        inside = input_ids < self.values.numel()
        ids = torch.where(inside, input_ids, torch.zeros_like(input_ids))
        is_number = self.is_number[ids] & inside
        offsets = self.proj(self.code(self.values[ids]))
        return torch.where(is_number.unsqueeze(-1), offsets, torch.zeros_like(offsets))
