"""One camera's images of an episode as one LeRobot video, and their stats.

lerobot encodes a video from an image file per frame (``encode_video_frames``)
or from frames queued one by one to an encoder thread; haul has the whole
episode in memory, so it hands the frames to PyAV in one pass with the
encoder settings of lerobot's ``VideoEncoderConfig``, and takes the image
stats from the frame sample lerobot's ``compute_episode_stats`` uses.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

#: Threads per encoder: haul runs one episode per worker process, so parallel
#: encoding threads would only add their overhead to the worker's CPU time.
ENCODER_THREADS = 1


def encode_video(images: np.ndarray, path: Path, *, fps: int, encoder) -> None:
    """Encode ``images`` (uint8, (T, H, W, 3), RGB) as the MP4 ``path``, one
    frame every 1/``fps`` s; ``encoder``: a lerobot ``VideoEncoderConfig``.

    An image equal to the one before (a render held over data frames) reuses
    that frame's pixel-format conversion: the file is the same, a quarter of
    the encoding time less at a 10-fps render. A stream of held renders gets a
    keyframe at each new render and a GOP as long as the longest hold, so a
    frame still decodes from the keyframe of its own render, while the held
    frames cost no keyframes: at a 2-fps render the file is 2.4x smaller, for
    the same encode time."""
    import av
    from av.video.frame import PictureType

    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"video images must be uint8 (T, H, W, 3), got {images.dtype} "
                         f"{images.shape}")
    if len(images) == 0:
        raise ValueError("a video needs at least one image")
    path.parent.mkdir(parents=True, exist_ok=True)
    repeat = repeats(images)
    hold = _longest_run(repeat)
    with av.open(str(path), "w") as out:
        options = encoder.get_codec_options(ENCODER_THREADS, as_strings=True)
        if hold > 1:
            options["g"] = str(max(int(options.get("g", 1)), hold))
        stream = out.add_stream(encoder.vcodec, fps, options=options)
        stream.pix_fmt = encoder.pix_fmt
        stream.height, stream.width = images.shape[1:3]
        stream.time_base = Fraction(1, fps)
        for i, image in enumerate(images):
            fresh = not repeat[i]
            if fresh:
                frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(
                    format=encoder.pix_fmt)
            frame.pts = i
            frame.pict_type = PictureType.I if fresh and hold > 1 else PictureType.NONE
            out.mux(stream.encode(frame))
        out.mux(stream.encode())


def repeats(images: np.ndarray) -> np.ndarray:
    """(T,) bool: each image equals the one before it (the first never does)."""
    out = np.zeros(len(images), dtype=bool)
    out[1:] = np.all(images[1:] == images[:-1], axis=tuple(range(1, images.ndim)))
    return out


def longest_hold(images: np.ndarray) -> int:
    """The longest run of equal consecutive images (1 when every image is new)."""
    return _longest_run(repeats(images))


def _longest_run(repeat: np.ndarray) -> int:
    best = run = 1
    for r in repeat[1:]:
        run = run + 1 if r else 1
        best = max(best, run)
    return best


#: Images at least this wide or high are strided to about ``STATS_SIZE`` for
#: their stats (lerobot's ``auto_downsample_height_width``, whose own bounds
#: are 300 and 150): at 224x224 lerobot's bound kept every pixel and the stats
#: of two streams cost more CPU than generating the episode; every fourth
#: pixel of each sampled frame still counts about 3,000 a frame.
STATS_THRESHOLD = 100
STATS_SIZE = 56


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of a camera stream, in [0, 1], shaped (3, 1, 1), from
    the frames lerobot samples for an episode (``sample_indices``), strided as
    ``STATS_*`` say: what ``compute_episode_stats`` gives an image feature."""
    from lerobot.datasets.compute_stats import (
        auto_downsample_height_width,
        get_feature_stats,
        sample_indices,
    )

    picked = [auto_downsample_height_width(np.asarray(images[i]).transpose(2, 0, 1),
                                           target_size=STATS_SIZE,
                                           max_size_threshold=STATS_THRESHOLD)
              for i in sample_indices(len(images))]
    stats = get_feature_stats(np.stack(picked), axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}
