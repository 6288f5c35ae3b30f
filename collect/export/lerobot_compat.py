"""Every use of lerobot's private names, in one place, behind a version check.

The export hands its frames to lerobot's own writer (``LeRobotDataset``), but two speed-ups reach
inside it: our video encoder takes the place of the dataset's streaming encoder (its
``_streaming_encoder`` attribute, whose ``_frame_queues`` / ``_threads`` / ``_dropped_frames`` we
also read), and ``save_episode``'s per-row ``embed_images`` pass is skipped for datasets without
image features. The video encoder also uses lerobot's statistics helpers. These are lerobot
0.4's internals; another lerobot fails here with one clear message instead of mid-export.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata

SUPPORTED = "0.4."  # the lerobot series these hooks were written against (pinned: 0.4.4)


class LerobotVersionError(RuntimeError):
    pass


def check_lerobot() -> str:
    """lerobot's version, if the hooks below fit it; else LerobotVersionError."""
    try:
        version = metadata.version("lerobot")
    except metadata.PackageNotFoundError:
        raise LerobotVersionError(
            "lerobot is not installed (bash scripts/setup.sh installs the pinned 0.4.4)"
        ) from None
    if not version.startswith(SUPPORTED):
        raise LerobotVersionError(
            f"lerobot {version} is installed; collect's export is written for lerobot {SUPPORTED}x (its streaming "
            "encoder and image-embedding hooks use private names): install lerobot==0.4.4 "
            "(requirements/constraints.txt)"
        )
    import lerobot.datasets.compute_stats as cs
    import lerobot.datasets.lerobot_dataset as lds

    missing = [
        f"{m.__name__}.{n}"
        for m, n in (
            (lds, "embed_images"),
            (cs, "RunningQuantileStats"),
            (cs, "auto_downsample_height_width"),
            (cs, "sample_indices"),
        )
        if not hasattr(m, n)
    ]
    if missing:
        raise LerobotVersionError(f"lerobot {version} lacks {', '.join(missing)}, which collect's export uses")
    return version


def stats_helpers() -> tuple:
    """lerobot's image statistics: (RunningQuantileStats, auto_downsample_height_width, sample_indices)."""
    from lerobot.datasets.compute_stats import RunningQuantileStats, auto_downsample_height_width, sample_indices

    return RunningQuantileStats, auto_downsample_height_width, sample_indices


def install_encoder(ds, encoder) -> None:
    """Our encoder in place of the dataset's streaming encoder (created with streaming_encoding=True);
    lerobot's writer calls it exactly as its own."""
    if not hasattr(ds, "_streaming_encoder"):
        raise LerobotVersionError("this lerobot's LeRobotDataset has no streaming encoder to replace")
    ds._streaming_encoder = encoder


def wait_for_encoders(ds) -> None:
    """lerobot's streaming encoder drops a frame when its queue stays full for 0.1 s (right for a
    live recording, wrong for an export): wait until every camera's queue has room."""
    enc = getattr(ds, "_streaming_encoder", None)
    if enc is None:
        return
    for key, q in getattr(enc, "_frame_queues", {}).items():
        thread = enc._threads.get(key)
        while q.full() and thread is not None and thread.is_alive():
            time.sleep(0.001)


def dropped_frames(ds) -> dict[str, int]:
    """Frames the dataset's streaming encoder dropped, per camera (none for ours)."""
    enc = getattr(ds, "_streaming_encoder", None)
    return {k: v for k, v in (getattr(enc, "_dropped_frames", None) or {}).items() if v}


@contextmanager
def no_image_embedding(features: dict) -> Iterator[None]:
    """Skip ``save_episode``'s ``embed_images`` (a row-by-row ``datasets.map`` that embeds image
    bytes) while a dataset without ``image`` features saves: it has nothing to embed, and the pass
    costs ~2 ms a frame in the main thread while the encoders wait. With image features lerobot's
    own function runs."""
    import lerobot.datasets.lerobot_dataset as lds

    if any(ft.get("dtype") == "image" for ft in features.values()):
        yield
        return
    original = lds.embed_images
    lds.embed_images = lambda dataset: dataset
    try:
        yield
    finally:
        lds.embed_images = original
