"""Keys written by :mod:`talker_rl.modules` beyond those of :mod:`talker_rl.schema`.

They are meant to move into :mod:`talker_rl.schema`; import them from
:mod:`talker_rl.modules`. Shapes omit the batch dimensions; ``L`` is the
prompt length (left-padded to the longest prompt of a batch).

The prompt keys are written by :meth:`talker_rl.modules.PromptBuilder.build_batch`
(or :meth:`talker_rl.modules.InContextVLA.build_prompts`) and read by
:class:`talker_rl.objectives.MaskedBCLoss`.
"""
from __future__ import annotations

from tensordict.utils import NestedKey

__all__ = [
    "PROMPT_KEY",
    "INPUT_IDS_KEY",
    "ATTENTION_MASK_KEY",
    "LABELS_KEY",
    "LABEL_MASK_KEY",
    "SEGMENT_IDS_KEY",
    "PROMPT_TRUNCATED_KEY",
    "GENERATED_CAPTION_KEY",
]

PROMPT_KEY: NestedKey = "prompt"
#: Token ids of the prompt, int64 ``[L]``: text ids for the instruction, the
#: evidence and the separator, placeholder ids (``<image>``, ``<state>``,
#: ``<action>``) where the policy inserts image, proprio and action-query
#: embeddings.
INPUT_IDS_KEY: NestedKey = (PROMPT_KEY, "input_ids")
#: Real token (``True``) or left padding (``False``), bool ``[L]``.
ATTENTION_MASK_KEY: NestedKey = (PROMPT_KEY, "attention_mask")
#: Target of each position, int64 ``[L]``: the text id at text positions
#: (predicted from the previous position), the action bin in
#: ``[0, num_bins)`` at action positions (predicted by the action query at
#: that position), ``-100`` where a position has no target.
LABELS_KEY: NestedKey = (PROMPT_KEY, "labels")
#: Supervised position of the scheme, bool ``[L]``.
LABEL_MASK_KEY: NestedKey = (PROMPT_KEY, "label_mask")
#: Segment code of each position, int64 ``[L]`` (``SEGMENT_*`` constants of
#: :mod:`talker_rl.modules`).
SEGMENT_IDS_KEY: NestedKey = (PROMPT_KEY, "segment_ids")
#: Caption tokens dropped to fit the context budget, int64 ``[1]`` (0 when
#: nothing was cut).
PROMPT_TRUNCATED_KEY: NestedKey = (PROMPT_KEY, "truncated_tokens")
#: Evidence written by the policy itself in ``evidence="generate"`` mode
#: (Gen-CoT), str (NonTensor). Kept at the root, like every string of the
#: schema (torchrl 0.14.1's ParallelEnv cannot copy strings in sub-tensordicts).
GENERATED_CAPTION_KEY: NestedKey = "generated_caption"
