"""Pictures and videos of rollouts, with the evidence drawn on the frames."""
from talker_rl.viz._overlay import marker_position, overlay_frame, overlay_rollout, write_overlay_video
from talker_rl.viz._video import read_video, write_video

__all__ = [
    "write_video",
    "read_video",
    "overlay_frame",
    "overlay_rollout",
    "write_overlay_video",
    "marker_position",
]
