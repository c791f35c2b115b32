"""A keyframe from a capture's own videos: decode frame F of every train camera, fit Gaussians to the pictures
(:mod:`codgs_warp.fitting`), and measure them on the held-out cameras.

::

    from codgs_warp.io import open_dataset
    from codgs_warp.keyframes_fit import fit_capture_keyframe
    report = fit_capture_keyframe(open_dataset("capture/"), 0, iterations=2000)
    report.gaussians.save_ply("keyframes/000000.ply")      # what `run --keyframes keyframes/` reads

Initialisation: the COLMAP capture's ``points3D`` (with their colours) when the model has points; otherwise a random
cloud inside the train cameras' common frustum (``init="random"`` forces it, ``init="points"`` refuses a capture without
points).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .cameras import CameraRig
from .fitting import FIT_PRESETS, FitConfig, FitResult, fit_keyframe
from .io.colmap import find_model, read_model
from .io.videos import iter_decodable_frames
from .metrics import psnr
from .rendering import render, scene_near_plane

__all__ = [
    "decode_train_frame",
    "train_pictures",
    "capture_points",
    "fit_capture_keyframe",
    "KeyframeReport",
    "InitMode",
    "held_out_psnr",
]

InitMode = Literal["auto", "points", "random"]


def decode_train_frame(paths, names, frame: int, width: int, height: int, transforms=None) -> np.ndarray:
    """uint8 [C,H,W,3] frame ``frame`` of each video in ``paths`` (one per camera ``names``), decoded in order up to
    that frame and no further; ``transforms`` (one callable per video, or None) maps each decoded picture to the
    calibrated frame (undistorted, resized) before its size is checked.

    Raises ``ValueError`` naming the file: a video of which no frame decodes, one that ends (or stops decoding) before
    ``frame``, one whose pictures are not ``width`` x ``height``.
    """
    out = []
    tfs = list(transforms) if transforms is not None else [None] * len(paths)
    for path, name, tf in zip(paths, names, tfs):
        got = None
        n = 0
        for t, img in enumerate(iter_decodable_frames(path)):
            n = t + 1
            if t == frame:
                got = img if tf is None else tf(img)
                break
        if got is None:
            if n == 0:
                raise ValueError(
                    f"{path}: no frame of camera {name}'s video decodes (cut or damaged); replace the video, or "
                    f"leave the camera "
                    "out of the capture"
                )
            raise ValueError(
                f"{path}: camera {name}'s video has {n} decodable frame{'s' if n != 1 else ''} (0..{n - 1}), so "
                f"frame {frame} "
                "does not exist there; choose an earlier --frame"
            )
        if got.shape[:2] != (height, width):
            raise ValueError(
                f"{path}: camera {name}'s pictures are {got.shape[1]}x{got.shape[0]}, the calibration says "
                f"{width}x{height}"
            )
        out.append(got)
    return np.stack(out)


def train_pictures(ds, frame: int) -> np.ndarray:
    """uint8 [C,H,W,3]: frame ``frame`` of every train camera of ``ds``, from the capture's own videos where the
    dataset offers them (``ds.train_sources()``: the original files and the transform to the calibrated frame; a
    COLMAP capture), so that one frame costs decoding up to it and nothing is re-encoded; else from its low-delay
    streams (``ds.train_videos``)."""
    sources = getattr(ds, "train_sources", None)
    if sources is not None:
        paths, transforms = sources()
        return decode_train_frame(paths, ds.train.names, frame, ds.train.width, ds.train.height, transforms)
    return decode_train_frame(ds.train_videos, ds.train.names, frame, ds.train.width, ds.train.height)


def capture_points(ds) -> tuple[np.ndarray, np.ndarray, str] | None:
    """(xyz [P,3] metres, rgb uint8 [P,3], where) of the capture's sparse points (COLMAP ``points3D``), or None when the
    layout has none or the model's points3D is missing or empty."""
    if getattr(ds, "layout", "") != "colmap":
        return None
    folder = find_model(ds.root)
    model = read_model(folder, points=True)
    if len(model.points) == 0:
        return None
    return (
        model.points.xyz.astype(np.float64),
        model.points.rgb.astype(np.uint8),
        os.path.join(folder, f"points3D{model.format}"),
    )


def held_out_psnr(
    gaussians, cameras: CameraRig, references: np.ndarray, *, background=(0.0, 0.0, 0.0), device=None
) -> list[float]:
    """PSNR (dB) of ``gaussians`` rendered for each camera against ``references`` (uint8 [C,H,W,3])."""
    out = render(
        gaussians, cameras, mode="rgb", device=device, near=scene_near_plane(gaussians, cameras), background=background
    )
    ref = references.astype(np.float32) / 255.0
    vals = np.atleast_1d(psnr(np.clip(out.rgb, 0.0, 1.0), ref))
    return [float(v) for v in vals]


@dataclass
class KeyframeReport:
    """A fitted keyframe and its measures.

    Attributes:
        gaussians: the fitted model.  frame: the frame it is the keyframe of.  fit: the
        :class:`~codgs_warp.fitting.FitResult`.
        train_psnr: dB over the train cameras (against their decoded pictures).
        test_psnr: dB per held-out camera (against the layout's reference images); empty without held-out cameras.
        true_test_psnr: the same for the capture's own keyframe of that frame, where it has one (None otherwise).
        init: "points (<file>, P points)" or "random cloud (P points)".
        seconds: decode + fit + evaluation.
    """

    gaussians: object
    frame: int
    fit: FitResult
    train_psnr: float
    test_psnr: list[float] = field(default_factory=list)
    true_test_psnr: list[float] | None = None
    init: str = ""
    seconds: float = 0.0

    def to_dict(self) -> dict:
        """The report as a JSON-ready dict (means of the PSNR lists, None for an empty one; the fit's history)."""

        def mean(v):
            return None if not v else float(np.mean(v))

        return {
            "frame": self.frame,
            "gaussians": int(self.gaussians.count),
            "iterations": self.fit.iterations,
            "train_psnr": self.train_psnr,
            "test_psnr": self.test_psnr,
            "test_psnr_mean": mean(self.test_psnr),
            "true_keyframe_test_psnr": self.true_test_psnr,
            "true_keyframe_test_psnr_mean": mean(self.true_test_psnr),
            "init": self.init,
            "fit_seconds": self.fit.seconds,
            "seconds": self.seconds,
            "history": self.fit.history,
        }


def fit_capture_keyframe(
    ds,
    frame: int,
    *,
    iterations: int | None = None,
    config: FitConfig | str = "fast",
    device=None,
    seed: int = 0,
    init: InitMode = "auto",
    random_points: int | None = None,
    progress: bool = False,
    notify=None,
) -> KeyframeReport:
    """Fit the keyframe of ``frame`` of the opened dataset ``ds`` (any layout) from its train cameras' videos.

    Args:
        ds: a :class:`~codgs_warp.io.Dataset`.
        frame: the frame (0..T-1); ``ValueError`` outside.
        iterations: Adam steps (None: the config's).
        config: a :class:`FitConfig` or a :data:`~codgs_warp.fitting.FIT_PRESETS` name.
        init: "auto" (the capture's points, else a random cloud), "points" (``ValueError`` for a capture without
            points), "random".
        random_points: size of the random cloud (None: the config's ``random_points``).
        notify: called with one-line notices (the initialisation chosen).
    """
    t0 = time.perf_counter()
    frame = ds.check_frame(frame)
    cfg = _fit_config(config, random_points)
    points, colors, desc = _initial_points(ds, init, cfg)
    images = train_pictures(ds, frame)
    if notify is not None:
        notify(f"initialisation: {desc}")
    res = fit_keyframe(
        ds.train,
        images,
        points=points,
        colors=colors,
        config=cfg,
        iterations=iterations,
        device=device,
        background=ds.background,
        seed=seed,
        progress=progress,
    )
    test, true = _held_out_psnrs(ds, frame, res.gaussians)
    return KeyframeReport(
        gaussians=res.gaussians,
        frame=frame,
        fit=res,
        train_psnr=res.train_psnr,
        test_psnr=test,
        true_test_psnr=true,
        init=desc,
        seconds=time.perf_counter() - t0,
    )


def _initial_points(ds, init: InitMode, cfg: FitConfig) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """(points [P,3] metres or None, their colours uint8 [P,3] or None, the notice's description) the fit starts
    from: the capture's sparse points, or None for a random cloud (see :func:`fit_capture_keyframe`'s ``init``).
    Raises ``ValueError`` for an unknown ``init``, and for ``init="points"`` on a capture without points."""
    if init not in ("auto", "points", "random"):
        raise ValueError(f"init must be 'auto', 'points' or 'random', got {init!r}")
    pts = None if init == "random" else capture_points(ds)
    if init == "points" and pts is None:
        where = ds.root if ds.layout == "colmap" else f"{ds.root} ({ds.layout} layout)"
        raise ValueError(
            f"{where}: the capture has no sparse points (COLMAP points3D.bin|txt, missing or empty); initialise "
            f"from a random "
            "cloud instead (--init random or auto)"
        )
    if pts is not None:
        desc = f"points ({pts[2]}, {len(pts[0])} points)"
        points, colors = pts[0], pts[1]
    else:
        desc = f"random cloud in the cameras' common frustum ({cfg.random_points} points)"
        points, colors = None, None
    return points, colors, desc


def _fit_config(config: FitConfig | str, random_points: int | None) -> FitConfig:
    """The :class:`FitConfig` of ``config`` (or of its :data:`~codgs_warp.fitting.FIT_PRESETS` name), with
    ``random_points`` for the random cloud when given (``ValueError`` below 1)."""
    cfg = FIT_PRESETS[config] if isinstance(config, str) else config
    if random_points is not None:
        if random_points < 1:
            raise ValueError(f"random_points must be >= 1, got {random_points}")
        cfg = replace(cfg, random_points=int(random_points))
    return cfg


def _held_out_psnrs(ds, frame: int, gaussians) -> tuple[list[float], list[float] | None]:
    """(PSNR dB per held-out camera of the fitted ``gaussians`` at ``frame``, the same for the capture's own keyframe
    of that frame or None where it has none); ([], None) without held-out cameras or reference images."""
    test, true = [], None
    refs = ds.reference_images(frame) if ds.test.count else None
    if refs is not None and len(refs):
        test = held_out_psnr(gaussians, ds.test, refs, background=ds.background, device=gaussians.device)
        kf = ds.load_keyframe(frame, device=gaussians.device) if frame in ds.keyframe_indices else None
        if kf is not None:
            true = held_out_psnr(kf, ds.test, refs, background=ds.background, device=gaussians.device)
    return test, true
