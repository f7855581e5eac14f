"""The counterfactual-evidence probe: does a policy follow its caption?

At fixed observations the probe moves the task object in the evidence and
measures how the policy's first action chunk moves. The counterfactual must
stay physically possible, so the new location is never invented: for
observation ``i`` (step ``s`` of demo episode ``i``) the evidence pipeline runs
on the observation as recorded, then the target object's pixel and depth are
replaced by those the same object had in episode ``j = i + 1`` (cyclically) at
the same step, where episode ``j``'s layout put it, and the caption renderer
renders that evidence; the gripper and every other claim stay those of
observation ``i``. The direction a caption-follower should move is what the
expert did differently in episode ``j``: ``e_i = mean_h a*_j[h] - mean_h
a*_i[h]`` over the first chunk's expert actions, on the position dimensions.
The policy's response is ``r_i = mean_h a(obs_i, counterfactual_i)[h] -
mean_h a(obs_i, factual_i)[h]``.

Figures (``counterfactual_probe``'s result):
    ``follow``: ``sum_i <r_i, e_i> / sum_i |e_i|^2``, the least-squares slope of
        the response on the expert's shift: 1 = moves as the expert would for
        the described location, 0 = ignores the caption, < 0 = moves away.
    ``toward``: fraction of pairs with ``<r_i, e_i> > 0`` (moved toward the described location).
    ``response``: mean ``|r_i|``; ``expert_shift``: mean ``|e_i|`` (action units).
    ``pairs``: observations probed.

``direction="object"`` compares ``r_i`` with the place the moved caption describes instead of the
expert's shift: ``d_i = p_j - p_i``, the named object's world position in episode ``j`` minus in
episode ``i`` (for translation actions along the world axes): it holds at any step, where the
expert's shift stands for it only while the two grippers are near each other.

Where the episodes name different objects, ``counterfactual_probe(..., by_target=True)`` pairs each
row with the next row naming the same object (a location of another object would describe an object
that is not in the scene).

A policy that reads no caption (plain BC, evaluated with empty captions) has
``r = 0``, so ``follow = 0`` by construction: the probe is reported for
In-Context policies.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import NonTensorStack, TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type

from talker_rl import schema

__all__ = ["counterfactual_pairs", "counterfactual_probe", "episode_steps"]


def episode_steps(dataset, *, step: int = 0) -> TensorDictBase:
    """Step ``step`` of every demo episode of an :class:`~talker_rl.data.SFTDataset` (one row per episode).

    Rows come with the expert's action chunk (``("vla_action", "chunk")``).
    Episodes shorter than ``step + 1`` are skipped.

    Raises:
        ValueError: for ``step < 0`` or when fewer than two episodes remain.
    """
    from talker_rl.data._demos import EPISODE_KEY
    from talker_rl.data._sft import storage_column

    if int(step) < 0:
        raise ValueError(f"step must be >= 0, got {step}.")
    episodes = storage_column(dataset.buffer, EPISODE_KEY).reshape(-1)
    starts = torch.nonzero(torch.cat([torch.ones(1, dtype=torch.bool), episodes[1:] != episodes[:-1]])).reshape(-1)
    rows = starts + int(step)
    inside = rows < episodes.numel()
    rows, starts = rows[inside], starts[inside]
    rows = rows[episodes[rows] == episodes[starts]]
    if rows.numel() < 2:
        raise ValueError(f"the probe needs at least two episodes with a step {step}, got {rows.numel()}.")
    return dataset.rows(rows)


def counterfactual_pairs(steps: TensorDictBase, evidence) -> tuple[TensorDictBase, TensorDictBase]:
    """The factual and counterfactual inputs of the probe (see the module docstring).

    Args:
        steps: rows ``[N]`` of distinct episodes at the same step
            (:func:`episode_steps`), with everything the evidence tools read
            (image, depth, segmentation, camera, instruction).
        evidence: the :class:`~talker_rl.data.EvidenceConfig` the policy was
            trained with (its tools and caption engine are rebuilt; rows are
            computed independently).

    Returns:
        ``(factual, counterfactual)``: copies of ``steps`` with the caption of
        the evidence as observed, and with the target moved to the next
        episode's location.

    Raises:
        ValueError: when the target is not located in a row (nothing to
            move), a caption comes out empty (not a keyframe), or the next
            episode's target is another object (its location would describe
            an object that is not in this scene).
    """
    from talker_rl.data import build_evidence

    pipeline = build_evidence(evidence)
    tools, renderer = pipeline[:-1], pipeline[-1]
    observed = tools(steps.clone())
    queries = observed.get(schema.OBJECT_QUERIES_KEY, None)
    names = [list(q) if isinstance(q, (list, tuple)) else [q] for q in (queries.tolist() if queries is not None else [])]
    mask = observed.get(schema.OBJECTS_MASK_KEY)
    uv, depth = observed.get(schema.OBJECTS_UV_KEY), observed.get(schema.OBJECTS_DEPTH_KEY)
    n = uv.shape[0]
    for i in range(n):
        j = (i + 1) % n
        if not bool(mask[i, 0]) or not bool(mask[j, 0]):
            raise ValueError(
                f"the target object is not located in row {i if not bool(mask[i, 0]) else j}: the probe moves a "
                "located target; probe steps where the detector sees it."
            )
        if names and names[i][:1] != names[j][:1]:
            raise ValueError(
                f"the counterfactual for row {i} would put {names[j][:1]} (the target of row {j}) into row {i}'s "
                f"scene, whose target is {names[i][:1]}: that object is not in the scene; probe episodes of one "
                "task, or pass by_target=True to counterfactual_probe (rows paired within each named object)."
            )
    moved = observed.clone()
    moved_uv, moved_depth = uv.clone(), depth.clone()
    moved_uv[:, 0] = uv.roll(-1, 0)[:, 0]
    moved_depth[:, 0] = depth.roll(-1, 0)[:, 0]
    moved.set(schema.OBJECTS_UV_KEY, moved_uv)
    moved.set(schema.OBJECTS_DEPTH_KEY, moved_depth)
    captions = [renderer(observed.clone()).get(schema.CAPTION_KEY).tolist(),
                renderer(moved).get(schema.CAPTION_KEY).tolist()]
    for texts in captions:
        for i, text in enumerate(texts):
            if not text:
                raise ValueError(f"row {i} got an empty caption: probe keyframe steps (step 0 of an episode is one).")
    factual, counterfactual = steps.clone(), steps.clone()
    factual.set(schema.CAPTION_KEY, NonTensorStack(*captions[0]))
    counterfactual.set(schema.CAPTION_KEY, NonTensorStack(*captions[1]))
    return factual, counterfactual


@torch.no_grad()
def counterfactual_probe(
    policy,
    steps: TensorDictBase,
    evidence,
    *,
    by_target: bool = False,
    direction: str = "expert",
    position_dims: Sequence[int] = (0, 1, 2),
    chunk_key=schema.ACTION_CHUNK_KEY,
    expert_key=schema.ACTION_CHUNK_KEY,
    object_pos_key=schema.OBJECT_POS_KEY,
) -> dict:
    """Measure how far the policy's first action chunk follows a counterfactual caption (module docstring).

    Args:
        policy: a ``TensorDictModule`` writing an action chunk ``[N, H, A]``
            at ``chunk_key`` (called greedily).
        steps: rows ``[N]`` from :func:`episode_steps`: observations,
            instruction and the expert's chunk at ``expert_key``.
        evidence: the policy's :class:`~talker_rl.data.EvidenceConfig` (see :func:`counterfactual_pairs`).

    Keyword Args:
        by_target: for tasks whose episodes name different objects (PickPlaceNamed): the rows are grouped by
            the instruction's named object (the first query of :class:`~talker_rl.transforms.InstructionParser`)
            and each group of two rows or more is probed on its own, every row paired with the next row of
            its group (moving one episode's target to where another episode had *another* object would describe
            an object that is not in the scene). The figures are then over all pairs of all groups (``follow``
            the least-squares slope over all of them), and ``"groups"`` holds each group's own figures.
            Default False (every row paired with the next row; mixed targets raise).
        direction: what the response is compared with. ``"expert"`` (default): the expert's shift
            ``e_i`` (module docstring), a proxy for where a caption-follower should go that holds while
            the two episodes' grippers are near each other (the first steps). ``"object"``: the
            described displacement itself, ``d_i = p_j - p_i``, the named object's world position
            (slot 0 of ``object_pos_key``) in the paired episode minus in this one: the place the moved
            caption describes, at any step. The position dims must then move the grip site along the
            world axes (robosuite's OSC, the point env); ``follow`` is in action units per metre and
            ``toward`` (scale-free) is the figure to read; ``"object_shift"`` (mean ``|d_i|``, metres)
            replaces ``"expert_shift"``.
        position_dims: action dimensions compared (the translation; robosuite's OSC: 0, 1, 2).
        chunk_key, expert_key: where the policy writes its chunk and where the rows hold the expert's.
        object_pos_key: the objects' world positions ``[N, K, 3]`` (``direction="object"``).

    Returns:
        ``{"pairs", "follow", "toward", "response", "expert_shift" | "object_shift"}`` (module
        docstring), with ``"groups": {object name: figures}`` when ``by_target``.

    Raises:
        ValueError: see :func:`counterfactual_pairs`; when the expert chunks
            are all equal (no shift to follow), a position dimension is
            outside the action, ``direction`` is unknown, ``direction="object"``
            has not three position dims, or (``by_target``) no named object has two rows.
        KeyError: ``direction="object"`` on rows without ``object_pos_key``.

    Examples:
        >>> import tempfile
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from talker_rl.data import EvidenceConfig, make_sft_buffer
        >>> from talker_rl.scripts.collect import CollectConfig, collect
        >>> root = tempfile.mkdtemp()
        >>> _ = collect(CollectConfig(env="testing:point", episodes=3, out=root, image_size=32, logger="none",
        ...                           videos=0), progress=False)
        >>> data = make_sft_buffer(root, chunk_size=2, captions="none", batch_size=1,
        ...                        action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4))
        >>> steps = episode_steps(data)
        >>> factual, moved = counterfactual_pairs(steps, EvidenceConfig(single_template=True))
        >>> factual["caption"][0] != moved["caption"][0]  # the cube moved, the gripper did not
        True
        >>> blind = TensorDictModule(lambda image: torch.zeros(image.shape[0], 2, 4),  # ignores every caption
        ...                          in_keys=[("observation", "image")], out_keys=[("vla_action", "chunk")])
        >>> counterfactual_probe(blind, steps, EvidenceConfig(single_template=True))["follow"]
        0.0
        >>> sorted(counterfactual_probe(blind, steps, EvidenceConfig(single_template=True), by_target=True)["groups"])
        ['red cube']
    """
    expert = steps.get(expert_key).float()
    dims = list(position_dims)
    if not dims or max(dims) >= expert.shape[-1] or min(dims) < -expert.shape[-1]:
        raise ValueError(f"position_dims {dims} must index the action's {expert.shape[-1]} dimensions.")
    if direction not in ("expert", "object"):
        raise ValueError(f"Unknown direction {direction!r}. Available: ['expert', 'object'].")
    if direction == "object":
        if len(dims) != 3:
            raise ValueError(
                f"direction='object' compares the response with a 3-D world displacement: position_dims must "
                f"name the three translation dims, got {dims}."
            )
        if steps.get(object_pos_key, None) is None:
            raise KeyError(
                f"counterfactual_probe(direction='object'): the rows have no {object_pos_key!r} (the objects' "
                "world positions); probe demos recorded with privileged object positions, or use direction='expert'."
            )
    keys = (direction, chunk_key, expert_key, object_pos_key)
    if not by_target:
        return _figures(*_responses(policy, steps, evidence, dims, *keys), direction)
    groups = {name: rows for name, rows in sorted(_rows_by_target(steps).items()) if len(rows) >= 2}
    if not groups:
        raise ValueError(
            "by_target=True: no named object has two rows to pair; probe more episodes (each object needs two)."
        )
    terms = {name: _responses(policy, steps[torch.tensor(rows)], evidence, dims, *keys)
             for name, rows in groups.items()}
    pooled = _figures(torch.cat([t[0] for t in terms.values()]), torch.cat([t[1] for t in terms.values()]), direction)
    return {**pooled, "groups": {name: _figures(*t, direction) for name, t in terms.items()}}


def _rows_by_target(steps: TensorDictBase) -> dict[str, list[int]]:
    """Row indices of ``steps`` per named object (the instruction's first query)."""
    from talker_rl.transforms import InstructionParser

    queries = InstructionParser()(steps.clone()).get(schema.OBJECT_QUERIES_KEY).tolist()
    rows: dict[str, list[int]] = {}
    for i, query in enumerate(queries):
        rows.setdefault(query[0] if isinstance(query, (list, tuple)) else query, []).append(i)
    return rows


def _responses(policy, steps, evidence, dims, direction, chunk_key, expert_key, object_pos_key):
    """``(r, e)``: the policy's response to the moved caption and the direction it is compared with (the
    expert's shift, or the named object's displacement), ``[N, len(dims)]`` each."""
    expert = steps.get(expert_key).float()
    factual_td, counter_td = counterfactual_pairs(steps, evidence)
    with set_interaction_type(InteractionType.DETERMINISTIC):
        factual = policy(factual_td).get(chunk_key).float()
        swapped = policy(counter_td).get(chunk_key).float()

    def translation(chunk: torch.Tensor) -> torch.Tensor:  # mean over the chunk's steps
        return chunk[..., dims].mean(-2)

    response = translation(swapped) - translation(factual)
    if direction == "object":
        target = steps.get(object_pos_key).float()[:, 0, :3]  # slot 0: the named object
        return response, target.roll(-1, 0) - target
    return response, translation(expert.roll(-1, 0)) - translation(expert)


def _figures(response: torch.Tensor, shift: torch.Tensor, direction: str = "expert") -> dict:
    energy = float((shift**2).sum())
    if energy == 0:
        what = "expert chunks" if direction == "expert" else "named objects' positions"
        raise ValueError(f"the {what} of the probed episodes are all equal: there is no shift to follow.")
    dot = (response * shift).sum(-1)
    return {
        "pairs": int(response.shape[0]),
        "follow": float(dot.sum()) / energy,
        "toward": float((dot > 0).float().mean()),
        "response": float(response.norm(dim=-1).mean()),
        f"{direction}_shift": float(shift.norm(dim=-1).mean()),
    }
