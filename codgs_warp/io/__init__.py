"""Dataset layouts: synthetic (written by ``codgs_warp.synth``), PanopticSports (Dynamic 3D Gaussians), N3DV and a
COLMAP-calibrated capture (``codgs_warp.io.capture``); keyframe sources in ``codgs_warp.io.keyframes``.

    from codgs_warp.io import open_dataset
    ds = open_dataset("data/basketball")      # picks the layout
    ds.train, ds.test                         # CameraRig of the input / held-out cameras
    ds.train_videos                           # one low-delay mp4 per train camera (encoded once and cached)
    g = ds.load_keyframe(0)                   # Gaussians, or None without a keyframe source
    ref = ds.reference_images(5)              # uint8 [C_test,H,W,3]

Every layout is one :class:`Layout` of :data:`LAYOUTS` (how a folder is recognised, which reader opens it, which of
the command line's capture options it takes); a new layout is a reader module and one entry there
(docs/EXTENDING.md). The fields are listed in docs/INTERFACES.md "Datasets".
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass

from .base import Dataset, cache_root, user_cache_dir

__all__ = ["Dataset", "Layout", "LAYOUTS", "open_dataset", "detect_layout", "cache_root", "user_cache_dir"]


def _has(name: str) -> Callable[[str], bool]:
    """A detector: the folder holds the file ``name``."""
    return lambda folder: os.path.isfile(os.path.join(folder, name))


def _is_colmap(folder: str) -> bool:
    from .capture import is_colmap_capture  # deferred: capture brings the codec (PyAV); the startup imports io

    return is_colmap_capture(folder)


@dataclass(frozen=True)
class Layout:
    """One capture layout: how its folders are recognised and which reader opens them.

    Attributes:
        name: the layout's name (``open_dataset(layout=...)``, ``Dataset.layout``, ``--layout``).
        marker: what :attr:`detect` looks for, in words (the message of a folder that matches no layout).
        detect: folder path -> whether the folder is of this layout; :func:`detect_layout` asks the layouts in
            :data:`LAYOUTS` order and takes the first that answers yes.
        reader: ``"module:Class"``, the :class:`~codgs_warp.io.base.Dataset` subclass that opens it (the module,
            relative to ``codgs_warp.io``, is imported only when a dataset of this layout is opened).
        test_cameras: the reader takes ``test_cameras`` (else the layout fixes its held-out cameras).
        reencodes: the reader re-encodes the videos (it takes ``gop``; else they stream as they are).
        resamples: the reader takes ``downsample`` (else it streams at its calibrated size).
        title: how messages name captures of this layout.
    """

    name: str
    marker: str
    detect: Callable[[str], bool]
    reader: str
    test_cameras: bool = False
    reencodes: bool = True
    resamples: bool = False
    title: str = ""

    def open(self, path: str, **options) -> Dataset:
        """The reader on the folder ``path`` with the layout's ``options``."""
        module, _, cls = self.reader.partition(":")
        return getattr(importlib.import_module(f"{__name__}.{module}"), cls)(path, **options)


LAYOUTS: dict[str, Layout] = {
    layout.name: layout
    for layout in (
        Layout(
            "synthetic",
            "dataset.json for the synthetic layout",
            _has("dataset.json"),
            "synthetic:SyntheticDataset",
            reencodes=False,
            title="synthetic",
        ),
        Layout(
            "panoptic",
            "train_meta.json for PanopticSports",
            _has("train_meta.json"),
            "panoptic:PanopticDataset",
            title="PanopticSports",
        ),
        Layout(
            "n3dv",
            "poses_bounds.npy for N3DV",
            _has("poses_bounds.npy"),
            "n3dv:N3DVDataset",
            test_cameras=True,
            resamples=True,
            title="N3DV",
        ),
        Layout(
            "colmap",
            "sparse/0/cameras.bin|txt and videos/ for a COLMAP capture",
            _is_colmap,
            "capture:ColmapDataset",
            test_cameras=True,
            resamples=True,
            title="COLMAP",
        ),
    )
}
"""The capture layouts by name, in detection order (the first whose ``detect`` matches a folder is its layout)."""


def detect_layout(path) -> str:
    """The layout of the dataset folder ``path``: the name of the first :data:`LAYOUTS` entry whose ``detect`` matches
    ("synthetic": dataset.json, "panoptic": train_meta.json, "n3dv": poses_bounds.npy, "colmap": sparse/0 or sparse
    with cameras.bin|txt, and videos/); ``ValueError`` when none matches."""
    p = os.fspath(path)
    if not os.path.isdir(p):
        raise OSError(f"{p}: not a dataset folder")
    for layout in LAYOUTS.values():
        if layout.detect(p):
            return layout.name
    markers = [layout.marker for layout in LAYOUTS.values()]
    raise ValueError(f"{p}: no dataset found (expected {', '.join(markers[:-1])}, or {markers[-1]})")


def open_dataset(path, *, layout: str | None = None, **options) -> Dataset:
    """Open the dataset at ``path`` (a folder, or a file in it such as its dataset.json / poses_bounds.npy).

    Args:
        layout: force one of :data:`LAYOUTS` ("synthetic" | "panoptic" | "n3dv" | "colmap"; default:
            :func:`detect_layout`).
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
    if kind not in LAYOUTS:
        raise ValueError(f"{p}: unknown layout {kind!r}, expected one of {tuple(LAYOUTS)}")
    return LAYOUTS[kind].open(p, **options)
