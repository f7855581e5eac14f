"""Videos: H.264 MP4s (probed with PyAV), GIFs, the mp4v fallback, and captions wrapped rather than cut."""
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from talker_rl import schema
from talker_rl.viz import _video, h264_available, overlay_frame, overlay_rollout, read_video, video_info, wrap_caption
from talker_rl.viz import write_video

av = pytest.importorskip("av")

LONG = (
    "<spatial>The white mug is 42 px to the right of and 44 px below the gripper; it is slightly nearer to the "
    "camera than the gripper, and the left plate is far behind it, near the edge of the table, next to the "
    "cookie box and the black bowl at the front.</spatial>"
)


def _frames(count, height, width, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(count, height, width, 3), dtype=np.uint8)


def test_mp4_is_h264_with_the_right_frames_and_size(tmp_path):
    assert h264_available()
    frames = np.zeros((9, 24, 40, 3), dtype=np.uint8)
    frames[:, :, :20] = (200, 30, 30)  # flat halves survive the lossy codec
    path = write_video(frames, tmp_path / "v.mp4", fps=10)
    info = video_info(path)
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p"
    assert (info["frames"], info["width"], info["height"]) == (9, 40, 24)
    assert info["fps"] == pytest.approx(10.0)
    back = read_video(path)
    assert back.shape == (9, 24, 40, 3)
    np.testing.assert_allclose(back[4, 12, 5].astype(int), (200, 30, 30), atol=12)
    np.testing.assert_allclose(back[4, 12, 35].astype(int), (0, 0, 0), atol=12)
    # the mp4 atom order of +faststart: the index (moov) before the data (mdat), for streaming players
    data = path.read_bytes()
    assert 0 < data.find(b"moov") < data.find(b"mdat")


def test_scale_and_odd_sizes(tmp_path):
    # TensorDict layout [T, 3, H, W], upscaled by 2 -> 2 * (15, 21) = (30, 42)
    frames = torch.from_numpy(_frames(3, 15, 21)).permute(0, 3, 1, 2)
    info = video_info(write_video(frames, tmp_path / "s.mp4", scale=2))
    assert (info["codec"], info["frames"], info["width"], info["height"]) == ("h264", 3, 42, 30)
    # odd sizes are padded by one repeated row / column (yuv420p needs even sizes)
    info = video_info(write_video(_frames(2, 15, 21), tmp_path / "odd.mp4"))
    assert (info["frames"], info["width"], info["height"]) == (2, 22, 16)


def test_gif_for_markdown_viewers(tmp_path):
    frames = _frames(4, 16, 24)
    path = write_video(frames, tmp_path / "v.gif", fps=5)
    info = video_info(path)
    assert (info["codec"], info["frames"], info["width"], info["height"]) == ("gif", 4, 24, 16)


def test_fallback_without_h264_warns_and_writes_mp4v(tmp_path, monkeypatch):
    monkeypatch.setattr(_video, "h264_available", lambda: False)
    with pytest.warns(RuntimeWarning, match=r"PyAV with the libx264 encoder is not available \(pip install av\)"):
        path = write_video(_frames(3, 16, 16), tmp_path / "old.mp4")
    info = video_info(path)
    assert (info["codec"], info["frames"]) == ("mpeg4", 3)


def test_bad_video_input(tmp_path):
    with pytest.raises(ValueError, match=r"path must end in one of \['.mp4', '.avi', '.gif'\], got 'v.mkv'"):
        write_video(_frames(1, 8, 8), tmp_path / "v.mkv")
    with pytest.raises(ValueError, match="frames is empty"):
        write_video(np.zeros((0, 8, 8, 3), np.uint8), tmp_path / "v.mp4")
    with pytest.raises(ValueError, match="fps must be > 0, got 0"):
        write_video(_frames(1, 8, 8), tmp_path / "v.mp4", fps=0)
    with pytest.raises(TypeError, match="frames must be uint8 RGB"):
        write_video(np.zeros((1, 8, 8, 3), np.float32), tmp_path / "v.mp4")
    assert not list(tmp_path.iterdir())
    with pytest.raises(FileNotFoundError, match="no video at"):
        video_info(tmp_path / "missing.mp4")


def test_wrap_caption_keeps_every_word_and_fits_the_panel():
    import cv2

    lines = wrap_caption(LONG, 144)
    assert len(lines) >= 6
    assert " ".join(lines) == " ".join(LONG.split())
    for line in lines:
        assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)[0][0] <= 144 - 6
    # a word wider than the line is split, not dropped
    assert "".join(wrap_caption("x" * 80, 60)) == "x" * 80


def _text_rows(frame, image_height):
    """Indices of the 12-px panel lines that hold text pixels."""
    panel = frame[image_height:]
    rows = []
    for index in range(panel.shape[0] // 12):
        band = panel[index * 12 + 2: (index + 1) * 12 + 2]
        if (band > 100).any():
            rows.append(index)
    return rows


def test_long_caption_is_wrapped_not_cut():
    image = np.full((16, 16, 3), 50, dtype=np.uint8)
    needed = len(wrap_caption(LONG, 48))
    assert needed > 4  # more than the old fixed 4 lines
    frame = overlay_frame(image, caption=LONG, step=3, scale=3)
    # header line + every caption line drawn
    assert _text_rows(frame, 48) == list(range(needed + 1))
    short = overlay_frame(image, caption="<spatial>ok</spatial>", step=3, scale=3)
    assert frame.shape[0] > short.shape[0]
    # an explicit smaller budget marks the cut with " ..."
    cut = overlay_frame(image, caption=LONG, step=3, scale=3, caption_lines=2)
    assert cut.shape[0] == short.shape[0] - 2 * 12


def test_rollout_frames_share_the_panel_of_the_longest_caption(tmp_path):
    steps = 3
    td = TensorDict({schema.IMAGE_KEY: torch.zeros(steps, 3, 16, 16, dtype=torch.uint8)}, batch_size=[steps])
    frames = overlay_rollout(td, captions=["", LONG, "<spatial>short</spatial>"], success=True, hold=1)
    assert frames.shape[0] == steps + 1
    needed = len(wrap_caption(LONG, 48))
    assert _text_rows(frames[1], 48) == list(range(needed + 1))
    path = write_video(frames, tmp_path / "r.mp4", fps=5)
    info = video_info(path)
    assert (info["codec"], info["frames"], info["width"], info["height"]) == ("h264", 4, 48, frames.shape[1])
