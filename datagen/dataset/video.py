"""One camera's images of an episode as one LeRobot video, and their stats.

lerobot encodes a video from an image file per frame (``encode_video_frames``)
or from frames queued one by one to an encoder thread; haul has the whole
episode in memory, so it hands the frames to PyAV in one pass with the
encoder settings of lerobot's ``VideoEncoderConfig``, and takes the image
stats from the frame sample lerobot's ``compute_episode_stats`` uses.

A camera rendered below the data rate is a :class:`HeldImages`: its renders
and, per data frame, the render that frame shows. Holding it that way costs
no copy of a render per frame and says which frames are new without comparing
images.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from fractions import Fraction
from functools import cached_property
from pathlib import Path

import numpy as np

from datagen.dataset import h264

log = logging.getLogger(__name__)

#: Threads per encoder: haul runs one episode per worker process, so parallel
#: encoding threads would only add their overhead to the worker's CPU time.
ENCODER_THREADS = 1


@dataclass(frozen=True)
class HeldImages:
    """A camera stream as its renders (uint8, (K, H, W, 3), RGB) and, for each
    data frame, the index of the render it shows (``index``, (T,))."""

    renders: np.ndarray
    index: np.ndarray

    def __post_init__(self) -> None:
        _check_images(self.renders)
        idx = self.index
        if idx.ndim != 1 or len(idx) == 0:
            raise ValueError("a video needs at least one image")
        if idx.min() < 0 or idx.max() >= len(self.renders):
            raise ValueError(f"held frame index outside the {len(self.renders)} renders")

    @classmethod
    def of(cls, images: np.ndarray | HeldImages) -> HeldImages:
        """``images`` as held renders: a full (T, H, W, 3) array keeps each image
        that differs from the one before."""
        if isinstance(images, HeldImages):
            return images
        images = _check_images(np.asarray(images))
        repeat = repeats(images)
        if not repeat.any():
            return cls(images, np.arange(len(images)))
        return cls(images[~repeat], np.cumsum(~repeat) - 1)

    def __len__(self) -> int:
        return len(self.index)

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.index), *self.renders.shape[1:])

    @cached_property
    def fresh(self) -> np.ndarray:
        """(T,) bool: the frame shows another render than the frame before (the first does)."""
        out = np.ones(len(self.index), dtype=bool)
        out[1:] = self.index[1:] != self.index[:-1]
        return out

    def longest_hold(self) -> int:
        """The most consecutive frames one render is held for (1 when all are new)."""
        starts = np.flatnonzero(self.fresh)
        return int(np.diff(np.append(starts, len(self.index))).max())

    def frames(self) -> np.ndarray:
        """The stream as one image per frame (T, H, W, 3): a copy of each held render."""
        return self.renders[self.index]


def _check_images(images: np.ndarray) -> np.ndarray:
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"video images must be uint8 (T, H, W, 3), got {images.dtype} "
                         f"{images.shape}")
    if len(images) == 0:
        raise ValueError("a video needs at least one image")
    return images


def encode_video(images: np.ndarray | HeldImages, path: Path, *, fps: int, encoder) -> None:
    """Encode ``images`` ((T, H, W, 3) uint8 RGB, or held renders) as the MP4
    ``path``, one frame every 1/``fps`` s; ``encoder``: a lerobot ``VideoEncoderConfig``.

    A stream of held renders gets a keyframe at each render and a GOP as long
    as the longest hold, so a frame decodes from the keyframe of its own
    render, and the held frames cost no keyframes: at a 2-fps render the file
    is 2.4x smaller. With H.264 its held frames are skip pictures written
    here (:mod:`datagen.dataset.h264`), not encoded: a 224x224 2-fps stream
    encodes in a third of the time, and decodes to the same pictures. A
    stream where every frame is new is encoded as lerobot encodes it."""
    held = HeldImages.of(images)
    path.parent.mkdir(parents=True, exist_ok=True)
    options = encoder.get_codec_options(ENCODER_THREADS, as_strings=True)
    hold = held.longest_hold()
    if hold > 1:
        options["g"] = str(max(int(options.get("g", 1)), hold))
        if encoder.vcodec in ("h264", "libx264"):
            try:
                _encode_skipping(held, path, fps=fps, encoder=encoder, options=options)
                return
            except h264.Unsupported as exc:
                log.debug("held frames are encoded, not skipped: %s", exc)
    _encode_each(held, path, fps=fps, encoder=encoder, options=options, keyframes=hold > 1)


def _open_stream(out, held: HeldImages, *, fps: int, encoder, options: dict):
    stream = out.add_stream(encoder.vcodec, fps, options=options)
    stream.pix_fmt = encoder.pix_fmt
    stream.height, stream.width = held.renders.shape[1:3]
    stream.time_base = Fraction(1, fps)
    return stream


def _picture(image: np.ndarray, pix_fmt: str):
    import av

    return av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format=pix_fmt)


def _encode_each(held: HeldImages, path: Path, *, fps: int, encoder, options: dict,
                 keyframes: bool) -> None:
    """Every frame through the encoder; a held frame reuses its render's
    pixel-format conversion, and each render is a keyframe where ``keyframes``."""
    import av
    from av.video.frame import PictureType

    fresh = held.fresh
    with av.open(str(path), "w") as out:
        stream = _open_stream(out, held, fps=fps, encoder=encoder, options=options)
        for i, k in enumerate(held.index):
            if fresh[i]:
                frame = _picture(held.renders[k], encoder.pix_fmt)
            frame.pts = i
            frame.pict_type = PictureType.I if fresh[i] and keyframes else PictureType.NONE
            out.mux(stream.encode(frame))
        out.mux(stream.encode())


def _encode_skipping(held: HeldImages, path: Path, *, fps: int, encoder,
                     options: dict) -> None:
    """Each render through the encoder as an IDR picture, each held frame as a
    skip picture after it. Raises :class:`h264.Unsupported` (before a packet is
    written) where the encoder's stream cannot carry skip pictures."""
    import av
    from av.video.frame import PictureType

    fresh = held.fresh
    starts = np.flatnonzero(fresh)
    with av.open(str(path), "w") as out:
        stream = _open_stream(out, held, fps=fps, encoder=encoder, options=options)
        # The renders first: the encoder may hold frames back, and the muxer
        # wants packets in order.
        coded = []
        for i in starts:
            frame = _picture(held.renders[held.index[i]], encoder.pix_fmt)
            frame.pts = int(i)
            frame.pict_type = PictureType.I
            coded += stream.encode(frame)
        coded += stream.encode()
        skips = h264.SkipPictures(h264.parse_parameter_sets(bytes(stream.codec_context.extradata)))
        if len(coded) != len(starts):
            raise h264.Unsupported(f"{len(coded)} packets for {len(starts)} renders")
        for i, packet in zip(starts, coded, strict=True):
            # A skip picture's frame_num counts from an IDR picture, decoded
            # in order (no reordering: dts = pts).
            if ((packet.pts, packet.dts) != (i, i)
                    or h264.NAL_IDR not in h264.nal_types(bytes(packet))):
                raise h264.Unsupported(f"the render at frame {i} is not an IDR picture "
                                       "in display order")
        time_base = Fraction(1, fps)
        renders = iter(coded)
        since = 0
        for i in range(len(held)):
            if fresh[i]:
                packet = next(renders)
                since = 0
            else:
                since += 1
                packet = av.Packet(skips.after_idr(since))
                packet.stream = stream
                # The stream's own time base is the container's once the
                # header is written; the frame times are in 1/fps.
                packet.time_base = time_base
                packet.pts = packet.dts = i
            packet.duration = 1
            out.mux(packet)


def repeats(images: np.ndarray) -> np.ndarray:
    """(T,) bool: each image equals the one before it (the first never does)."""
    out = np.zeros(len(images), dtype=bool)
    out[1:] = np.all(images[1:] == images[:-1], axis=tuple(range(1, images.ndim)))
    return out


def longest_hold(images: np.ndarray | HeldImages) -> int:
    """The longest run of equal consecutive images (1 when every image is new)."""
    return HeldImages.of(images).longest_hold()


#: Images at least this wide or high get haul's own stats: each channel's
#: values counted over every ``STATS_THRESHOLD // STATS_SIZE``-th pixel
#: (lerobot's ``auto_downsample_height_width``, whose own bounds are 300 and
#: 150) of the frames lerobot samples. lerobot's ``get_feature_stats`` (used
#: below this size) histograms each sampled pixel as a float in 5,000 bins: at
#: 224x224 it kept every pixel and the stats of two streams cost more CPU than
#: generating the episode. Counting a render's 256 values once, weighted by how
#: many sampled frames hold it, gives its figures (quantiles to the value, not
#: interpolated) at a twentieth of the cost of its histograms of every fourth
#: pixel; every fourth pixel still counts about 3,000 a frame.
STATS_THRESHOLD = 100
STATS_SIZE = 56


def image_stats(images: np.ndarray | HeldImages) -> dict[str, np.ndarray]:
    """Per-channel stats of a camera stream, in [0, 1], shaped (3, 1, 1), from
    the frames lerobot samples for an episode (``sample_indices``), as
    ``STATS_*`` say: what ``compute_episode_stats`` gives an image feature."""
    from lerobot.datasets.compute_stats import (
        DEFAULT_QUANTILES,
        auto_downsample_height_width,
        get_feature_stats,
        sample_indices,
    )

    held = HeldImages.of(images)
    sampled = held.index[sample_indices(len(held))]
    if max(held.renders.shape[1:3]) < STATS_THRESHOLD:
        picked = held.renders[sampled].transpose(0, 3, 1, 2)
        stats = get_feature_stats(picked, axis=(0, 2, 3), keepdims=True)
        return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0)
                for k, v in stats.items()}
    renders, weight = np.unique(sampled, return_counts=True)
    counts = np.zeros((3, 256))
    for r, w in zip(renders, weight, strict=True):
        pixels = auto_downsample_height_width(held.renders[r].transpose(2, 0, 1),
                                              target_size=STATS_SIZE,
                                              max_size_threshold=STATS_THRESHOLD)
        for c in range(3):
            counts[c] += w * np.bincount(pixels[c].ravel(), minlength=256)
    return _counted_stats(counts, frames=len(sampled), quantiles=DEFAULT_QUANTILES)


def _counted_stats(counts: np.ndarray, *, frames: int,
                   quantiles: list[float]) -> dict[str, np.ndarray]:
    """Stats of uint8 channels from their value counts ((C, 256)), in [0, 1]."""
    values = np.arange(256.0)
    n = counts.sum(axis=1)
    mean = counts @ values / n
    var = counts @ values**2 / n - mean**2
    seen = counts > 0
    cum = np.cumsum(counts, axis=1)

    def shaped(v: np.ndarray) -> np.ndarray:
        return (np.asarray(v, dtype=np.float64) / 255.0).reshape(-1, 1, 1)

    out = {
        "min": shaped(seen.argmax(axis=1)),
        "max": shaped(255 - seen[:, ::-1].argmax(axis=1)),
        "mean": shaped(mean),
        "std": shaped(np.sqrt(np.maximum(var, 0.0))),
        "count": np.array([frames]),
    }
    for q in quantiles:
        # The smallest value that at least a fraction q of the pixels reach.
        at = np.array([np.searchsorted(cum[c], q * n[c]) for c in range(len(counts))])
        out[f"q{int(q * 100):02d}"] = shaped(np.minimum(at, 255))
    return out
