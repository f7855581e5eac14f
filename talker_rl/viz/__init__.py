"""Pictures and videos of rollouts, with the evidence drawn on the frames.

Videos: ``.mp4`` files are H.264 through PyAV (they play in browsers, VS Code,
GitHub, TensorBoard and W&B), ``.gif`` animated GIFs, ``.avi`` Motion-JPEG;
see :func:`write_video`.
"""
from talker_rl.viz._overlay import (
    marker_position,
    overlay_frame,
    overlay_rollout,
    wrap_caption,
    write_overlay_video,
)
from talker_rl.viz._video import VIDEO_SUFFIXES, h264_available, read_video, video_info, write_video

__all__ = [
    "write_video",
    "read_video",
    "video_info",
    "h264_available",
    "VIDEO_SUFFIXES",
    "overlay_frame",
    "overlay_rollout",
    "write_overlay_video",
    "marker_position",
    "wrap_caption",
]
