"""A faster stand-in for lerobot's streaming video encoder, with the same interface and results.

lerobot's ``StreamingVideoEncoder`` (one thread per camera, PyAV) converts each frame through PIL,
computes image statistics on every frame and encodes at libx264's default preset. This one keeps
lerobot's container, codec, GOP (2) and quality (crf 30), and changes three things:
- RGB -> YUV 4:2:0 with OpenCV instead of PIL + swscale;
- the image statistics on lerobot's own sample of frames (``compute_stats.sample_indices``, the
  sample its non-streaming path uses) when the episode length is known, in batches of frames;
- libx264's ``ultrafast`` preset (``H264_PRESET``): files a little larger than lerobot's AV1.
It never drops a frame: a full queue blocks the producer (an export must not lose frames; a live
recorder would rather drop, which is why lerobot's does). lerobot's writer does everything else.
`collect bench export` measures each against lerobot's own encoder (docs/benchmarks.md).
"""

from __future__ import annotations

import queue
import shutil
import tempfile
import threading
from fractions import Fraction
from pathlib import Path

import numpy as np

# The fastest x264 preset: the export is CPU-bound, and the files stay within ~20% of lerobot's AV1.
H264_PRESET = "ultrafast"


class _CameraThread(threading.Thread):
    def __init__(
        self, path: Path, fps: int, vcodec: str, options: dict, frames: queue.Queue, stats_at: set[int] | None
    ):
        super().__init__(daemon=True, name=f"encode-{path.stem}")
        self.path, self.fps, self.vcodec, self.options = path, fps, vcodec, options
        self.frames, self.stats_at = frames, stats_at
        self.result: tuple[str, object] | None = None
        self.cancelled = threading.Event()

    def run(self) -> None:
        import av
        import cv2

        from collect.export.lerobot_compat import stats_helpers

        RunningQuantileStats, auto_downsample_height_width, _ = stats_helpers()

        container = stream = None
        stats = RunningQuantileStats()
        sampled = []  # the sampled frames, downsampled as lerobot does; one stats update at the end
        n = 0
        try:
            while not self.cancelled.is_set():
                img = self.frames.get()
                if img is None:
                    break
                if container is None:
                    h, w = img.shape[:2]
                    container = av.open(str(self.path), "w")
                    stream = container.add_stream(self.vcodec, self.fps, options=self.options)
                    stream.pix_fmt, stream.width, stream.height = "yuv420p", w, h
                    stream.time_base = Fraction(1, self.fps)
                frame = av.VideoFrame.from_ndarray(cv2.cvtColor(img, cv2.COLOR_RGB2YUV_I420), format="yuv420p")
                frame.pts, frame.time_base = n, Fraction(1, self.fps)
                for packet in stream.encode(frame):
                    container.mux(packet)
                if self.stats_at is None or n in self.stats_at:
                    small = auto_downsample_height_width(img.transpose(2, 0, 1))
                    # float: lerobot squares the batch, which would wrap around in uint8
                    sampled.append(small.transpose(1, 2, 0).reshape(-1, small.shape[0]).astype(np.float32))
                    if len(sampled) >= 64:  # bounded memory when every frame is sampled
                        stats.update(np.concatenate(sampled))
                        sampled.clear()
                n += 1
            if sampled:
                stats.update(np.concatenate(sampled))
            if stream is not None:
                for packet in stream.encode():
                    container.mux(packet)
            if container is not None:
                container.close()
            self.result = ("ok", stats.get_statistics() if n >= 2 else None)
        except Exception as exc:  # reported to the producer by feed_frame / finish_episode
            if container is not None:
                try:
                    container.close()
                except Exception:
                    pass
            self.result = ("error", f"{type(exc).__name__}: {exc}")


class FastVideoEncoder:
    """Same methods as lerobot's ``StreamingVideoEncoder`` (start_episode, feed_frame,
    finish_episode, cancel_episode, close); installed on a ``LeRobotDataset`` created with
    ``streaming_encoding=True``. Set ``episode_length`` before an episode's first frame to sample
    the statistics as lerobot does (otherwise every frame counts)."""

    def __init__(
        self,
        fps: int,
        vcodec: str = "h264",
        crf: int = 30,
        g: int = 2,
        preset: str | None = None,
        threads: int = 1,
        queue_maxsize: int = 16,
    ):
        self.fps, self.vcodec, self.queue_maxsize = fps, vcodec, queue_maxsize
        self.options = {"g": str(g), "crf": str(crf)}
        if vcodec in ("h264", "hevc"):
            self.options["preset"] = preset or H264_PRESET
            self.options["threads"] = str(threads)
        elif vcodec == "libsvtav1":
            self.options["preset"] = str(preset if preset is not None else 12)
            self.options["svtav1-params"] = f"lp={threads}"
        self.episode_length: int | None = None
        self._threads: dict[str, _CameraThread] = {}
        self._frame_queues: dict[str, queue.Queue] = {}
        self._dropped_frames: dict[str, int] = {}  # always empty: kept for the export's check
        self._dirs: list[Path] = []

    def start_episode(self, video_keys: list[str], temp_dir: Path) -> None:
        from collect.export.lerobot_compat import stats_helpers

        sample_indices = stats_helpers()[2]

        self.cancel_episode()
        stats_at = set(sample_indices(self.episode_length)) if self.episode_length else None
        for key in video_keys:
            d = Path(tempfile.mkdtemp(dir=temp_dir))
            self._dirs.append(d)
            q: queue.Queue = queue.Queue(maxsize=self.queue_maxsize)
            t = _CameraThread(
                d / f"{key.replace('/', '_')}_streaming.mp4", self.fps, self.vcodec, self.options, q, stats_at
            )
            t.start()
            self._threads[key], self._frame_queues[key] = t, q

    def _raise_if_failed(self, key: str) -> None:
        t = self._threads[key]
        if not t.is_alive():
            why = t.result[1] if t.result is not None and t.result[0] == "error" else "it is not running"
            raise RuntimeError(f"video encoder for {key} failed: {why}")

    def feed_frame(self, video_key: str, image: np.ndarray) -> None:
        if video_key not in self._threads:
            raise RuntimeError("No active episode. Call start_episode() first.")
        img = np.ascontiguousarray(image)
        if img.ndim == 3 and img.shape[0] == 3 and img.shape[2] != 3:
            img = np.ascontiguousarray(img.transpose(1, 2, 0))
        if img.dtype != np.uint8:
            img = (img * 255).astype(np.uint8)
        while True:  # block (never drop), but notice a dead encoder
            self._raise_if_failed(video_key)
            try:
                self._frame_queues[video_key].put(img, timeout=0.5)
                return
            except queue.Full:
                continue

    def finish_episode(self) -> dict[str, tuple[Path, dict | None]]:
        if not self._threads:
            raise RuntimeError("No active episode to finish.")
        for key, q in self._frame_queues.items():
            if self._threads[key].is_alive():
                q.put(None)
        results = {}
        for key, t in self._threads.items():
            t.join()
            if t.result is None or t.result[0] != "ok":
                raise RuntimeError(f"video encoder for {key} failed: {t.result[1] if t.result else 'no result'}")
            results[key] = (t.path, t.result[1])
        self._threads, self._frame_queues = {}, {}
        self.episode_length = None
        return results

    def cancel_episode(self) -> None:
        for key, t in self._threads.items():
            t.cancelled.set()
            try:
                self._frame_queues[key].put_nowait(None)
            except queue.Full:
                pass
            t.join(timeout=5)
        self._threads, self._frame_queues = {}, {}
        for d in self._dirs:
            shutil.rmtree(d, ignore_errors=True)
        self._dirs = []

    def close(self) -> None:
        self.cancel_episode()
