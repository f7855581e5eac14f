"""Pictures and videos of rollouts."""
from talker_rl.viz._video import read_video, write_video

__all__ = ["write_video", "read_video"]
