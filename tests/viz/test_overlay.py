"""Overlays: markers at the evidence pixels in the source colours, read back from PNG and MP4."""
import numpy as np
import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.envs import TransformedEnv

from talker_rl import schema
from talker_rl.envs import make_env
from talker_rl.viz import read_video
from talker_rl.viz._overlay import (
    GRIPPER_COLOUR,
    KEYFRAME_COLOUR,
    SOURCE_COLOURS,
    marker_position,
    overlay_frame,
    overlay_rollout,
    write_overlay_video,
)


def _step(gripper_uv, objects_uv, sources, *, keyframe=True, visible=True):
    count = len(objects_uv)
    td = TensorDict(
        {
            schema.IMAGE_KEY: torch.full((3, 40, 40), 60, dtype=torch.uint8),
            schema.GRIPPER_UV_KEY: torch.tensor([gripper_uv], dtype=torch.float32),
            schema.GRIPPER_VISIBLE_KEY: torch.tensor([visible]),
            schema.OBJECTS_UV_KEY: torch.tensor(objects_uv, dtype=torch.float32),
            schema.OBJECTS_SOURCE_KEY: torch.tensor(sources),
            schema.OBJECTS_MASK_KEY: torch.ones(count, dtype=torch.bool),
            schema.KEYFRAME_KEY: torch.tensor([keyframe]),
        },
        batch_size=[],
    )
    td.set(schema.OBJECT_NAMES_KEY, NonTensorStack(*[f"obj{i}" for i in range(count)]))
    return td


def _png_roundtrip(frame, path):
    import cv2

    assert cv2.imwrite(str(path), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def test_marker_position_is_the_upscaled_pixel_centre():
    assert marker_position((0, 0), 1) == (0, 0)
    assert marker_position((10, 4), 3) == (31, 13)  # pixel 10 covers columns 30..32
    assert marker_position((2.0, 7.0), 4) == (10, 30)  # round(9.5) -> 10 (even), 29.5 -> 30


def test_markers_at_the_evidence_pixels_in_the_source_colours(tmp_path):
    td = _step([8.0, 30.0], [[30.0, 10.0], [12.0, 12.0], [float("nan"), float("nan")]],
               [schema.SOURCE_DETECTOR, schema.SOURCE_VLM, schema.SOURCE_NONE])
    frame = _png_roundtrip(overlay_frame(td[schema.IMAGE_KEY], td, caption="<spatial>x</spatial>", scale=3),
                           tmp_path / "frame.png")
    assert frame.shape[1] == 120 and frame.shape[0] > 120  # image plus the text panel
    for uv, colour in (((8.0, 30.0), GRIPPER_COLOUR), ((30.0, 10.0), SOURCE_COLOURS[schema.SOURCE_DETECTOR]),
                       ((12.0, 12.0), SOURCE_COLOURS[schema.SOURCE_VLM])):
        col, row = marker_position(uv, 3)
        assert tuple(frame[row, col]) == colour, uv
        assert tuple(frame[row + 2, col - 2]) == colour  # a disc, not a dot
    # the keyframe border, the untouched background, and an abstained object drawn nowhere
    assert tuple(frame[0, 60]) == KEYFRAME_COLOUR
    assert tuple(frame[60, 100]) == (60, 60, 60)
    assert not (frame[:120] == SOURCE_COLOURS[schema.SOURCE_NONE]).all(-1).any()
    # no keyframe: no border; an invisible gripper: no gripper marker
    plain = overlay_frame(td[schema.IMAGE_KEY], _step([8.0, 30.0], [[30.0, 10.0]], [1], keyframe=False,
                                                      visible=False), scale=3)
    assert tuple(plain[0, 60]) == (60, 60, 60)
    col, row = marker_position((8.0, 30.0), 3)
    assert tuple(plain[row, col]) == (60, 60, 60)


def test_a_video_frame_shows_the_env_evidence(tmp_path):
    """A real rollout of the point env through the oracle pipeline: markers where the evidence says."""
    from talker_rl.scripts.evaluate import build_evidence

    env = TransformedEnv(make_env("testing:point", image_size=48), build_evidence({"period": 2}))
    env.set_seed(0)
    rollout = env.rollout(4, break_when_any_done=False)
    env.close()
    path = write_overlay_video(rollout, tmp_path / "v.avi", success=False, scale=4, hold=2)
    frames = read_video(path)
    assert frames.shape[0] == 4 + 2
    step = rollout[0]
    col, row = marker_position(step[schema.OBJECTS_UV_KEY][0].tolist(), 4)
    assert int(step[schema.OBJECTS_SOURCE_KEY][0]) == schema.SOURCE_DETECTOR
    # MJPG is lossy: compare with a tolerance
    np.testing.assert_allclose(frames[0][row, col].astype(int), SOURCE_COLOURS[schema.SOURCE_DETECTOR], atol=40)
    col, row = marker_position(step[schema.GRIPPER_UV_KEY][0].tolist(), 4)
    np.testing.assert_allclose(frames[0][row, col].astype(int), GRIPPER_COLOUR, atol=40)
    # the lossless check of the same frame through PNG
    exact = _png_roundtrip(overlay_rollout(rollout, scale=4, hold=0)[0], tmp_path / "f.png")
    assert tuple(exact[row, col]) == GRIPPER_COLOUR


def test_bad_input():
    with pytest.raises(ValueError, match="image must be uint8 RGB"):
        overlay_frame(np.zeros((8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="scale must be >= 1, got 0"):
        overlay_frame(np.zeros((8, 8, 3), dtype=np.uint8), scale=0)
    with pytest.raises(ValueError, match=r"trajectory must be \[T\]"):
        overlay_rollout(TensorDict({}, batch_size=[]))
    with pytest.raises(ValueError, match="captions holds 1 entries for a trajectory of 2 steps"):
        overlay_rollout(TensorDict({schema.IMAGE_KEY: torch.zeros(2, 3, 8, 8, dtype=torch.uint8)}, batch_size=[2]),
                        captions=["a"])
