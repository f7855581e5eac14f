"""CaptionRenderer: evidence keys -> one ``<spatial>`` caption per keyframe."""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.captions import CAPTION_KEY, CaptionEngine, EvidenceKeys, EvidenceTuple
from talker_rl.transforms._base import _KeyframeToolTransform

__all__ = ["CaptionRenderer"]


class CaptionRenderer(_KeyframeToolTransform):
    """Renders each keyframe's evidence into a ``<spatial>...</spatial>`` caption.

    On a keyframe row (``keyframe_key`` set, or every row when the data has no
    keyframe flag) the evidence keys of the row are read into an
    :class:`~talker_rl.captions.EvidenceTuple`, its pool of round-trip-filtered
    realisations is built by the :class:`~talker_rl.captions.CaptionEngine`,
    and one realisation is drawn uniformly. The draw depends only on the
    engine's seed and the tuple, so annotating the same demos twice, in any
    batch order, gives the same captions. Other rows get ``""``
    (``non_keyframe="empty"``, nothing is injected) or the last keyframe's
    caption (``non_keyframe="carry"``).

    Reads (per step): the gripper evidence (``GRIPPER_UV_KEY`` ``[*B, A, 2]``,
    ``GRIPPER_VISIBLE_KEY`` ``[*B, A]``, ``GRIPPER_DEPTH_KEY`` ``[*B, A]``,
    ``GRIPPER_OPEN_KEY`` ``[*B, A]``), the object evidence (``OBJECTS_*_KEY``
    ``[*B, K(, 2)]``), the object names (root ``"object_queries"`` if present,
    else ``schema.OBJECT_NAMES_KEY``) and, when present, the VLM descriptions
    and all matches (see :class:`~talker_rl.captions.EvidenceKeys`). Writes::

        "caption"   NonTensor str [*B]   "<spatial>...</spatial>" or ""

    at the root (:data:`talker_rl.captions.CAPTION_KEY`): torchrl 0.14.1's
    ``ParallelEnv`` cannot step a sub-tensordict that mixes tensors and
    strings, so the caption cannot live under ``"evidence"``.

    State lives in the TensorDict: in an env (``reset`` / ``step``) a
    ``"carry"`` row copies the previous step's caption from the step's input
    (a reset row starts with ``""``; ``"_reset"`` masks reset only their rows).
    On a TensorDict (``forward``: replay-buffer samples, stored data) each row
    is rendered alone by default (``"carry"`` rows without a keyframe keep the
    caption they hold); with ``time_dim`` / ``traj_key`` captions are carried
    along time within each episode, restarting after ``("next", "done")``
    and where the trajectory id changes.

    Args:
        engine (CaptionEngine | None): the realiser. Default
            ``CaptionEngine(seed=seed, pool_size=pool_size, single_template=single_template, invalid=invalid)``.

    Keyword Args:
        seed (int): engine seed when ``engine`` is None. Default 0.
        pool_size (int): realisations per tuple when ``engine`` is None. Default 24.
        single_template (bool): the naive template ablation. Default False.
        invalid (str): ``"raise"`` or ``"abstain"`` for invalid evidence.
            Default ``"raise"``.
        non_keyframe (str): ``"empty"`` or ``"carry"``. Default ``"empty"``.
        caption_key (NestedKey): output. Default :data:`talker_rl.captions.CAPTION_KEY`.
        keyframe_key (NestedKey): keyframe flag ``[*B, 1]``. Default ``schema.KEYFRAME_KEY``.
        keys (EvidenceKeys | None): where the evidence lives. Default: the schema keys.
        time_dim (int | None), traj_key (NestedKey | None): ``forward``'s time mode.

    Raises:
        ValueError: for an unknown ``non_keyframe``; on a keyframe with invalid
            evidence (``invalid="raise"``).
        KeyError: when the gripper evidence is missing on a keyframe.

    Examples:
        >>> import torch
        >>> from tensordict import NonTensorStack, TensorDict
        >>> from talker_rl import schema
        >>> from talker_rl.transforms import CaptionRenderer
        >>> td = TensorDict({
        ...     schema.IMAGE_KEY: torch.zeros(2, 3, 64, 64, dtype=torch.uint8),
        ...     schema.GRIPPER_UV_KEY: torch.tensor([[[30.0, 20.0]], [[31.0, 20.0]]]),
        ...     schema.GRIPPER_VISIBLE_KEY: torch.tensor([[True], [True]]),
        ...     schema.OBJECTS_UV_KEY: torch.tensor([[[50.0, 40.0]], [[50.0, 40.0]]]),
        ...     schema.OBJECTS_SOURCE_KEY: torch.tensor([[1], [1]]),
        ...     schema.KEYFRAME_KEY: torch.tensor([[True], [False]]),
        ... }, batch_size=[2])
        >>> td = td.set(schema.OBJECT_NAMES_KEY, NonTensorStack.from_list([["red cube"], ["red cube"]]))
        >>> rows_alone = CaptionRenderer(single_template=True, non_keyframe="carry")(td.clone())
        >>> print(list(rows_alone["caption"]))  # row 1 has no keyframe and no caption of its own
        ['<spatial>gripper: (x=30, y=20); red cube: (x=50, y=40)</spatial>', '']
        >>> along_time = CaptionRenderer(single_template=True, non_keyframe="carry", time_dim=0)(td.clone())
        >>> print(list(along_time["caption"]))  # dim 0 is time: row 1 carries row 0's caption
        ['<spatial>gripper: (x=30, y=20); red cube: (x=50, y=40)</spatial>', '<spatial>gripper: (x=30, y=20); red cube: (x=50, y=40)</spatial>']
    """

    def __init__(
        self,
        engine: CaptionEngine | None = None,
        *,
        seed: int = 0,
        pool_size: int = 24,
        single_template: bool = False,
        invalid: Literal["raise", "abstain"] = "raise",
        non_keyframe: Literal["empty", "carry"] = "empty",
        caption_key: NestedKey = CAPTION_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        keys: EvidenceKeys | None = None,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if non_keyframe not in ("empty", "carry"):
            raise ValueError(f"non_keyframe must be 'empty' or 'carry', got {non_keyframe!r}.")
        if engine is None:
            engine = CaptionEngine(
                seed=seed, pool_size=pool_size, single_template=single_template, invalid=invalid, keys=keys
            )
        elif keys is not None:
            engine.keys = keys
        ek = engine.keys
        super().__init__(
            in_keys=[ek.gripper_uv],
            out_keys=[caption_key],
            keyframe_key=keyframe_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.engine = engine
        self.non_keyframe = non_keyframe
        self.carry = non_keyframe == "carry"
        self.caption_key = caption_key

    # -- the tool-transform interface: one string output, no tensors ----------
    def _fields(self, td: TensorDictBase) -> dict:
        return {}

    def _spec_fields(self, observation_spec: Composite) -> dict:
        return {}

    def _string_fields(self) -> dict:
        return {self.caption_key: None}

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        flat = td.reshape(-1) if td.batch_dims != 1 else td
        captions = []
        for row in rows.tolist():
            step = flat[row] if td.batch_dims else td
            t = EvidenceTuple.from_tensordict(step, keys=self.engine.keys, invalid=self.engine.invalid)
            captions.append(self.engine.sample(t))
        return {}, {self.caption_key: captions}, None, None
