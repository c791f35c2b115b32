"""Dataset layouts: synthetic (``codgs_warp.synth``), PanopticSports (Dynamic 3D Gaussians), N3DV and a
COLMAP-calibrated
capture (``codgs_warp.io.capture``); keyframe sources in ``codgs_warp.io.keyframes``.

    from codgs_warp.io import open_dataset
    ds = open_dataset("data/basketball")      # picks the layout
    ds.train, ds.test                         # CameraRig of the input / held-out cameras
    ds.train_videos                           # one low-delay mp4 per train camera (encoded once and cached)
    g = ds.load_keyframe(0)                   # Gaussians, or None without a keyframe source
    ref = ds.reference_images(5)              # uint8 [C_test,H,W,3]

The fields are listed in docs/INTERFACES.md "Datasets".
"""

from __future__ import annotations

import os

from .base import Dataset, cache_root, user_cache_dir

__all__ = ["Dataset", "open_dataset", "detect_layout", "cache_root", "user_cache_dir"]

LAYOUTS = ("synthetic", "panoptic", "n3dv", "colmap")


def detect_layout(path) -> str:
    """The layout of the dataset folder ``path``: "synthetic" (dataset.json), "panoptic" (train_meta.json),
    "n3dv" (poses_bounds.npy) or "colmap" (sparse/0 or sparse with cameras.bin|txt, and videos/); ``ValueError``
    when none matches."""
    p = os.fspath(path)
    if not os.path.isdir(p):
        raise OSError(f"{p}: not a dataset folder")
    if os.path.isfile(os.path.join(p, "dataset.json")):
        return "synthetic"
    if os.path.isfile(os.path.join(p, "train_meta.json")):
        return "panoptic"
    if os.path.isfile(os.path.join(p, "poses_bounds.npy")):
        return "n3dv"
    from .capture import is_colmap_capture

    if is_colmap_capture(p):
        return "colmap"
    raise ValueError(
        f"{p}: no dataset found (expected dataset.json for the synthetic layout, train_meta.json for "
        "PanopticSports, poses_bounds.npy for N3DV, or sparse/0/cameras.bin|txt and videos/ for a COLMAP capture)"
    )


def open_dataset(path, *, layout: str | None = None, **options) -> Dataset:
    """Open the dataset at ``path`` (a folder, or a file in it such as its dataset.json / poses_bounds.npy).

    Args:
        layout: force "synthetic" | "panoptic" | "n3dv" | "colmap" (default: :func:`detect_layout`).
        options: layout options: for "panoptic" ``fps``, ``gop``, ``crf``, ``preset``, ``x264_params``,
            ``cache_dir``, ``progress``; for "n3dv" also ``downsample`` (default 0.5) and ``test_cameras``
            (default ("cam00",)); for "colmap" ``test_cameras`` (default: the first camera), ``gop``, ``crf``,
            ``preset``, ``x264_params``, ``downsample`` (default 1), ``cache_dir``, ``progress``, ``notify``;
            for "synthetic" ``check_videos``.
    """
    p = os.fspath(path)
    if os.path.isfile(p):
        p = os.path.dirname(os.path.abspath(p))
    kind = layout or detect_layout(p)
    if kind == "synthetic":
        from .synthetic import SyntheticDataset

        return SyntheticDataset(p, **options)
    if kind == "panoptic":
        from .panoptic import PanopticDataset

        return PanopticDataset(p, **options)
    if kind == "n3dv":
        from .n3dv import N3DVDataset

        return N3DVDataset(p, **options)
    if kind == "colmap":
        from .capture import ColmapDataset

        return ColmapDataset(p, **options)
    raise ValueError(f"{p}: unknown layout {kind!r}, expected one of {LAYOUTS}")
