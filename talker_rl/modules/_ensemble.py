"""PolicyEnsemble: several trained policies acting on the mean of their action-bin distributions."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.nn.probabilistic import InteractionType, interaction_type
from tensordict.utils import NestedKey
from torch import nn

from talker_rl import schema

__all__ = ["PolicyEnsemble"]

# the members' attributes that must agree: the ensemble mixes distributions over the same bins
# of the same action chunk, read the same way
_SHARED = ("action_dim", "chunk_size", "action_decode", "decode_window", "state_dim", "evidence",
           "relative_action_dims", "relative_action_scale")


class PolicyEnsemble(TensorDictModuleBase):
    """Acts with several :class:`~talker_rl.modules.InContextVLA` policies at once.

    Each member computes its action logits ``[*B, H, A, num_bins]`` from the
    same inputs (its own prompt, state normalisation and weights); the
    ensemble's distribution per action token is the mean of the members'
    bin probabilities (a uniform mixture). The action is read from the
    mixture as a member reads its own distribution: the most likely bin
    (``action_decode="argmax"``) or the probability-weighted mean of the bin
    centres near it (``"local-mean"``); with ``InteractionType.RANDOM`` the
    tokens are drawn from the mixture. An ensemble of one policy acts as
    that policy (to float rounding of the softmax).

    Training seeds of one recipe disagree most where the demonstrations do
    (docs/recipe.md: the seed spread is the largest effect measured); mixing
    their distributions keeps the actions they agree on.

    Args:
        members (Sequence[InContextVLA]): the policies, at least one. They
            must agree on ``action_dim``, ``chunk_size``, ``num_bins``, the
            action bounds, ``action_decode``, ``decode_window``,
            ``state_dim`` and ``evidence`` (Gen-CoT members, which write
            their own evidence, are refused).

    Keyword Args:
        chunk_key (NestedKey): where the chunk ``[*B, H, A]`` is written.
            Defaults to ``schema.ACTION_CHUNK_KEY``.
        tokens_key (NestedKey): where the tokens ``[*B, H, A]`` are written.
            Defaults to ``schema.ACTION_TOKENS_KEY``.

    Raises:
        ValueError: no member, a member that generates its evidence, or
            members that disagree on one of the attributes above (named).
        TypeError: a member that is not an ``InContextVLA``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from talker_rl.modules import InContextVLA, PolicyEnsemble
        >>> def member(seed):
        ...     torch.manual_seed(seed)
        ...     return InContextVLA(action_dim=2, chunk_size=1, num_bins=8, hidden_size=32, num_layers=1,
        ...                         num_heads=2, image_patch_size=8, image_grid_size=2).eval()
        >>> a, b = member(0), member(1)
        >>> td = TensorDict({("observation", "image"): torch.zeros(3, 16, 16, dtype=torch.uint8),
        ...                  "language_instruction": "lift the cube", "caption": ""})
        >>> ensemble = PolicyEnsemble([a, b])
        >>> probs = (a.acting_logits(td).softmax(-1) + b.acting_logits(td).softmax(-1)) / 2
        >>> tokens = ensemble(td.clone())["vla_action", "tokens"]
        >>> print(torch.equal(tokens, probs.argmax(-1)), ensemble.chunk_size, len(ensemble.members))
        True 1 2
    """

    def __init__(
        self,
        members: Sequence[nn.Module],
        *,
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        tokens_key: NestedKey = schema.ACTION_TOKENS_KEY,
    ) -> None:
        from talker_rl.modules._policy import InContextVLA

        super().__init__()
        members = list(members)
        if not members:
            raise ValueError("members must hold at least one policy, got none.")
        for index, member in enumerate(members):
            if not isinstance(member, InContextVLA):
                raise TypeError(f"members[{index}] must be an InContextVLA, got {type(member).__name__}.")
        first = members[0]
        if first.evidence == "generate":
            raise ValueError(
                "members generate their own evidence (Gen-CoT, evidence='generate'): each would act on the text it "
                "wrote, so their action distributions do not describe one prompt; ensemble In-Context or BC policies."
            )
        for index, member in enumerate(members[1:], start=1):
            for name in _SHARED:
                mine, theirs = getattr(first, name, None), getattr(member, name, None)
                if mine != theirs:
                    raise ValueError(
                        f"members[{index}] has {name}={theirs!r} but members[0] has {name}={mine!r}; an ensemble "
                        "mixes distributions over the same action bins: pass policies trained with the same recipe."
                    )
            if member.action_tokenizer.num_bins != first.action_tokenizer.num_bins:
                raise ValueError(
                    f"members[{index}] has num_bins={member.action_tokenizer.num_bins} but members[0] has "
                    f"num_bins={first.action_tokenizer.num_bins}; pass policies trained with the same recipe."
                )
            for name, buffer in first.action_tokenizer.state_dict().items():
                other = member.action_tokenizer.state_dict().get(name)
                if other is None or not torch.equal(buffer, other):
                    raise ValueError(
                        f"members[{index}]'s action tokenizer has other bounds ({name}) than members[0]'s: the same "
                        "bin means another action; pass policies trained on the same action space."
                    )
        self.members = nn.ModuleList(members)
        self.chunk_key = chunk_key
        self.tokens_key = tokens_key
        in_keys: list = []
        for member in members:
            in_keys += [key for key in member.in_keys if key not in in_keys]
        self.in_keys = in_keys
        self.out_keys = [chunk_key, tokens_key]

    # what evaluation reads from a policy
    @property
    def chunk_size(self) -> int:
        return self.members[0].chunk_size

    @property
    def action_dim(self) -> int:
        return self.members[0].action_dim

    @property
    def state_dim(self):
        return self.members[0].state_dim

    @property
    def evidence(self) -> str:
        return self.members[0].evidence

    def mixture(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The mean of the members' bin probabilities, ``[*B, H, A, num_bins]`` (float32)."""
        probs = None
        for member in self.members:
            p = member.acting_logits(tensordict).float().softmax(-1)
            probs = p if probs is None else probs + p
        return probs / len(self.members)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        first = self.members[0]
        probs = self.mixture(tensordict)
        if (interaction_type() or InteractionType.DETERMINISTIC) == InteractionType.RANDOM:
            flat = probs.reshape(-1, probs.shape[-1])
            tokens = torch.multinomial(flat, 1).reshape(probs.shape[:-1])
            chunk = first.action_tokenizer.decode(tokens)
        else:
            tokens = probs.argmax(-1)
            if first.action_decode == "local-mean":
                # decode_local_mean takes logits: log of a distribution softmaxes back to it
                chunk = first.decode_local_mean(probs.clamp_min(1e-30).log())
            else:
                chunk = first.action_tokenizer.decode(tokens)
        if hasattr(first, "absolute_chunk"):  # relative bins: the step from the state
            chunk = first.absolute_chunk(chunk, tensordict)
        tensordict.set(self.tokens_key, tokens)
        tensordict.set(self.chunk_key, chunk.to(torch.float32))
        return tensordict
