"""CaptionRenderer: evidence keys -> one ``<spatial>`` caption per keyframe."""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, NonTensor
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.captions import CAPTION_KEY, CaptionEngine, EvidenceKeys, EvidenceTuple

__all__ = ["CaptionRenderer"]


def _nest(rows: list[str], batch_shape: torch.Size):
    nested: list = rows
    for size in reversed(batch_shape[1:]):
        nested = [nested[i : i + size] for i in range(0, len(nested), size)]
    return nested


class CaptionRenderer(Transform):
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

    In an env (``reset`` / ``step``) the last caption of each env of the batch
    is kept inside the transform (partial resets clear only their rows); on a
    TensorDict (``forward``: replay-buffer samples, stored trajectories) the
    last batch dim is read as time and ``"carry"`` carries captions along it,
    restarting where ``("next", "done")`` ends an episode.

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

    Raises:
        ValueError: for an unknown ``non_keyframe``; on a keyframe with invalid
            evidence (``invalid="raise"``).
        KeyError: when the gripper evidence is missing on a keyframe.

    Examples:
        >>> import torch
        >>> from tensordict import NonTensorStack, TensorDict
        >>> from talker_rl import schema
        >>> from talker_rl.transforms._captions import CaptionRenderer
        >>> td = TensorDict({
        ...     schema.IMAGE_KEY: torch.zeros(2, 3, 64, 64, dtype=torch.uint8),
        ...     schema.GRIPPER_UV_KEY: torch.tensor([[[30.0, 20.0]], [[31.0, 20.0]]]),
        ...     schema.GRIPPER_VISIBLE_KEY: torch.tensor([[True], [True]]),
        ...     schema.OBJECTS_UV_KEY: torch.tensor([[[50.0, 40.0]], [[50.0, 40.0]]]),
        ...     schema.OBJECTS_SOURCE_KEY: torch.tensor([[1], [1]]),
        ...     schema.KEYFRAME_KEY: torch.tensor([[True], [False]]),
        ... }, batch_size=[2])
        >>> td = td.set(schema.OBJECT_NAMES_KEY, NonTensorStack.from_list([["red cube"], ["red cube"]]))
        >>> out = CaptionRenderer(single_template=True, non_keyframe="carry")(td)
        >>> print(list(out["caption"]))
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
        super().__init__(in_keys=[ek.gripper_uv], out_keys=[caption_key])
        self.engine = engine
        self.non_keyframe = non_keyframe
        self.caption_key = caption_key
        self.keyframe_key = keyframe_key
        self._memory: list[str] | None = None

    # -- specs ------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.caption_key] = NonTensor(
            shape=observation_spec.shape, example_data="", device=observation_spec.device
        )
        return observation_spec

    # -- rendering ----------------------------------------------------------------
    def _keyframes(self, td: TensorDictBase, n: int) -> list[bool]:
        flag = td.get(self.keyframe_key, None)
        if flag is None:
            return [True] * n
        return flag.reshape(n, -1).any(-1).tolist()

    def _render_rows(self, td: TensorDictBase, rows: list[int]) -> dict[int, str]:
        if not rows:
            return {}
        flat = td.reshape(-1) if td.batch_dims != 1 else td
        out = {}
        for row in rows:
            step = flat[row] if td.batch_dims else td
            t = EvidenceTuple.from_tensordict(step, keys=self.engine.keys, invalid=self.engine.invalid)
            out[row] = self.engine.sample(t)
        return out

    def _write(self, td: TensorDictBase, captions: list[str]) -> TensorDictBase:
        if td.batch_dims == 0:
            td.set(self.caption_key, NonTensorData(captions[0]))
        else:
            td.set(self.caption_key, NonTensorStack.from_list(_nest(captions, td.batch_size)))
        return td

    def _gated(self, td: TensorDictBase, reset: list[bool] | None) -> TensorDictBase:
        n = td.batch_size.numel()
        keyframes = self._keyframes(td, n)
        if self._memory is None or len(self._memory) != n:
            self._memory = [""] * n
        if reset is not None:
            keyframes = [k and r for k, r in zip(keyframes, reset)]
            for row, r in enumerate(reset):
                if r:
                    self._memory[row] = ""
        rendered = self._render_rows(td, [i for i, k in enumerate(keyframes) if k])
        captions = []
        for row in range(n):
            if row in rendered:
                self._memory[row] = rendered[row]
                captions.append(rendered[row])
            else:
                captions.append(self._memory[row] if self.non_keyframe == "carry" else "")
        return self._write(td, captions)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._gated(next_tensordict, reset=None)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._gated(next_tensordict, reset=None)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = tensordict_reset.batch_size.numel()
        mask = None if tensordict is None else tensordict.get("_reset", None)
        reset = [True] * n if mask is None else mask.reshape(n, -1).any(-1).tolist()
        return self._gated(tensordict_reset, reset=reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Annotate a TensorDict without env state (replay-buffer samples, stored trajectories).

        The last batch dim is read as time: keyframe rows get a caption, the
        others ``""`` or (``"carry"``) the last caption of the same episode.
        """
        n = tensordict.batch_size.numel()
        keyframes = self._keyframes(tensordict, n)
        rendered = self._render_rows(tensordict, [i for i, k in enumerate(keyframes) if k])
        captions = [rendered.get(i, "") for i in range(n)]
        if self.non_keyframe == "carry" and tensordict.batch_dims:
            steps = tensordict.batch_size[-1]
            done = tensordict.get(("next", schema.DONE_KEY), None)
            done = None if done is None else done.reshape(n, -1).any(-1).tolist()
            for row in range(n):
                t = row % steps
                if row in rendered or t == 0:
                    continue
                if done is not None and done[row - 1]:
                    continue  # a new episode starts here
                captions[row] = captions[row - 1]
        return self._write(tensordict, captions)
