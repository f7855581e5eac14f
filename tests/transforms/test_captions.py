"""CaptionRenderer: online in (batched) envs, offline on stored trajectories and replay-buffer samples."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.captions import CAPTION_KEY, CaptionEngine, EvidenceTuple, RoundTripFilter
from talker_rl.testing import PointTabletopEnv
from talker_rl.transforms import make_evidence_pipeline
from talker_rl.transforms import CaptionRenderer


def make_env(non_keyframe="empty", period=3):
    pipeline = make_evidence_pipeline(max_objects=2, period=period)
    pipeline.append(CaptionRenderer(seed=0, non_keyframe=non_keyframe))
    return TransformedEnv(PointTabletopEnv(image_size=64, max_episode_steps=8), pipeline)


def captions_of(td):
    return list(td.get(CAPTION_KEY).tolist())


def test_single_env_specs_and_keyframe_gating():
    env = make_env()
    env.set_seed(0)
    check_env_specs(env)
    rollout = env.rollout(7, break_when_any_done=False)
    keyframes = rollout["evidence", "keyframe"].squeeze(-1).tolist()
    captions = captions_of(rollout)
    assert keyframes[0] and any(not k for k in keyframes)
    for k, caption in zip(keyframes, captions):
        assert bool(caption) == k
        if k:
            assert caption.startswith("<spatial>") and caption.endswith("</spatial>")
    # each caption is faithful to the evidence of its own step
    for t in range(len(captions)):
        if keyframes[t]:
            evidence = EvidenceTuple.from_tensordict(rollout[t])
            assert RoundTripFilter().check(evidence, captions[t]).ok
            assert captions[t] in CaptionEngine(seed=0).pool(evidence)
    env.close()


def test_carry_mode_repeats_the_last_caption():
    env = make_env(non_keyframe="carry")
    env.set_seed(1)
    rollout = env.rollout(6, break_when_any_done=False)
    keyframes = rollout["evidence", "keyframe"].squeeze(-1).tolist()
    captions = captions_of(rollout)
    for t in range(1, len(captions)):
        assert captions[t] and (keyframes[t] or captions[t] == captions[t - 1])
    env.close()


def test_serial_env_specs():
    env = SerialEnv(2, make_env)
    env.set_seed(0)
    check_env_specs(env)
    rollout = env.rollout(3)
    assert all(captions_of(rollout)[i][0].startswith("<spatial>") for i in range(2))
    env.close()


def test_parallel_env_specs():
    env = ParallelEnv(2, functools.partial(make_env, "carry"))
    try:
        env.set_seed(0)
        check_env_specs(env)
        rollout = env.rollout(3)
        assert all(c.startswith("<spatial>") for row in captions_of(rollout) for c in row)
    finally:
        env.close()


def test_offline_annotation_equals_online_and_works_on_replay_buffer_samples():
    env = make_env()
    env.set_seed(3)
    rollout = env.rollout(8, break_when_any_done=False)
    online = captions_of(rollout)
    stored = rollout.exclude(CAPTION_KEY)
    offline = captions_of(CaptionRenderer(seed=0)(stored.clone()))
    assert offline == online
    # replay buffer: the renderer as a sampling transform
    buffer = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=5, transform=CaptionRenderer(seed=0))
    buffer.extend(stored)
    sample = buffer.sample()
    for caption, keyframe in zip(captions_of(sample), sample["evidence", "keyframe"].squeeze(-1).tolist()):
        assert bool(caption) == keyframe
    env.close()


def test_offline_carry_restarts_at_episode_boundaries():
    def row(u, keyframe, done):
        return TensorDict({
            schema.IMAGE_KEY: torch.zeros(3, 32, 32, dtype=torch.uint8),
            schema.GRIPPER_UV_KEY: torch.tensor([[u, 5.0]]),
            schema.GRIPPER_VISIBLE_KEY: torch.tensor([True]),
            schema.KEYFRAME_KEY: torch.tensor([keyframe]),
            ("next", schema.DONE_KEY): torch.tensor([done]),
        }, batch_size=[])
    td = torch.stack([row(1.0, True, False), row(2.0, False, True), row(3.0, False, False)])
    out = captions_of(CaptionRenderer(single_template=True, non_keyframe="carry", time_dim=0)(td.clone()))
    assert out == ["<spatial>gripper: (x=1, y=5)</spatial>"] * 2 + [""]
    out = captions_of(CaptionRenderer(single_template=True, time_dim=0)(td.clone()))
    assert out == ["<spatial>gripper: (x=1, y=5)</spatial>", "", ""]
    # rows alone (no time declared): nothing is carried from row 0 to row 1
    out = captions_of(CaptionRenderer(single_template=True, non_keyframe="carry")(td.clone()))
    assert out == ["<spatial>gripper: (x=1, y=5)</spatial>", "", ""]


def test_seeded_and_deterministic_per_tuple():
    env = make_env()
    env.set_seed(5)
    rollout = env.rollout(4, break_when_any_done=False).exclude(CAPTION_KEY)
    a = captions_of(CaptionRenderer(seed=0)(rollout.clone()))
    b = captions_of(CaptionRenderer(seed=0)(rollout.clone()))
    c = captions_of(CaptionRenderer(seed=7)(rollout.clone()))
    assert a == b and a != c
    env.close()


def test_errors():
    with pytest.raises(ValueError, match="non_keyframe must be 'empty' or 'carry', got 'last'"):
        CaptionRenderer(non_keyframe="last")
    td = TensorDict({schema.IMAGE_KEY: torch.zeros(1, 3, 8, 8, dtype=torch.uint8)}, batch_size=[1])
    with pytest.raises(KeyError, match="Run GripperProjection first"):
        CaptionRenderer()(td)
    td = TensorDict({
        schema.IMAGE_KEY: torch.zeros(1, 3, 8, 8, dtype=torch.uint8),
        schema.GRIPPER_UV_KEY: torch.tensor([[[1.0, 1.0]]]),
        schema.OBJECTS_UV_KEY: torch.tensor([[[float("nan"), 1.0]]]),
        schema.OBJECTS_SOURCE_KEY: torch.tensor([[1]]),
    }, batch_size=[1])
    td.set(schema.OBJECT_NAMES_KEY, NonTensorStack.from_list([["cube"]]))
    with pytest.raises(ValueError, match="pixel .nan, 1.0. is NaN or outside"):
        CaptionRenderer()(td.clone())
    out = CaptionRenderer(invalid="abstain", single_template=True)(td.clone())
    assert captions_of(out) == ["<spatial>gripper: (x=1, y=1); cube could not be located</spatial>"]


def make_caption_pipeline():
    pipeline = make_evidence_pipeline(max_objects=2, period=3)
    pipeline.append(CaptionRenderer(seed=0, non_keyframe="carry"))
    return pipeline


from _battery import TransformBattery  # noqa: E402


class TestCaptionRendererBattery(TransformBattery):
    make_transform = staticmethod(make_caption_pipeline)
    out_keys = [CAPTION_KEY]
    model_key = schema.KEYFRAME_KEY


def test_carry_reads_the_previous_caption_from_the_input():
    renderer = CaptionRenderer(single_template=True, non_keyframe="carry")
    prev = TensorDict({}, batch_size=[2])
    prev.set(CAPTION_KEY, NonTensorStack.from_list(["<spatial>a</spatial>", "<spatial>b</spatial>"]))
    nxt = TensorDict({schema.KEYFRAME_KEY: torch.tensor([[False], [False]])}, batch_size=[2])
    out = renderer._step(prev, nxt)
    assert captions_of(out) == ["<spatial>a</spatial>", "<spatial>b</spatial>"]
    assert captions_of(CaptionRenderer(single_template=True)._step(prev, nxt.clone())) == ["", ""]
