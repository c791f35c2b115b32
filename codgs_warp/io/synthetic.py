"""The synthetic layout written by :func:`codgs_warp.synth.write_dataset`: the PanopticSports calibration plus
streams and ground truth (the folder tree is in :mod:`codgs_warp.synth.dataset`).

The streams are ``videos/<cam>.mp4`` as written (already low delay); keyframes are ``keyframes/%06d.ply``;
ground truth ``gt/%06d.npz`` (means, quats, visible) and ``gt/labels.npz``; reference images of the held-out
views ``gt_images/<cam>/%06d.png``.
"""

from __future__ import annotations

import os

import numpy as np

from ..codec import probe
from .base import Dataset, load_json, require
from .panoptic import load_ply_keyframe, ply_keyframes, read_image, read_meta

__all__ = ["SyntheticDataset"]


class SyntheticDataset(Dataset):
    """A synthetic dataset folder (``dataset.json`` with ``"layout": "synthetic"``).

    Raises ``ValueError`` naming the file and key for malformed ``dataset.json`` / meta files, frame or camera
    counts that disagree, and a video whose resolution differs from its calibration.
    """

    layout = "synthetic"

    def __init__(self, root, *, check_videos: bool = True):
        root = os.fspath(root)
        djson = os.path.join(root, "dataset.json")
        info = load_json(djson)
        layout = require(info, "layout", djson)
        if layout != "synthetic":
            raise ValueError(f"{djson}: key 'layout' is {layout!r}, expected 'synthetic'")
        frames = require(info, "frames", djson)
        fps = require(info, "fps", djson)
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise ValueError(f"{djson}: key 'frames' must be a positive integer, got {frames!r}")
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
            raise ValueError(f"{djson}: key 'fps' must be a positive number, got {fps!r}")
        for key in ("preset", "seed", "gop"):
            require(info, key, djson)
        self.info = info
        train, _, T = read_meta(os.path.join(root, "train_meta.json"))
        test, _, T_test = read_meta(os.path.join(root, "test_meta.json"))
        for name, n in (("train_meta.json", T), ("test_meta.json", T_test)):
            if n != frames:
                raise ValueError(
                    f"{os.path.join(root, name)}: key 'fn' has {n} frames but {djson} key 'frames' says {frames}"
                )
        for key, rig in (("train_cameras", train), ("test_cameras", test)):
            if key in info and [str(c) for c in info[key]] != list(rig.names):
                raise ValueError(
                    f"{djson}: key '{key}' lists {info[key]} but the meta file has cameras {list(rig.names)}"
                )
        self._plys = ply_keyframes(os.path.join(root, "keyframes"))
        super().__init__(
            root,
            train=train,
            test=test,
            num_frames=frames,
            fps=float(fps),
            keyframe_indices=[t for t in self._plys if t < frames],
            has_ground_truth=True,
            background=info.get("background", (0.0, 0.0, 0.0)),
        )
        self.preset = info["preset"]
        self.seed = info["seed"]
        self.gop = info["gop"]
        self._train_videos = [os.path.join(root, "videos", f"{n}.mp4") for n in train.names]
        self._test_videos = [os.path.join(root, "videos", f"{n}.mp4") for n in test.names]
        if check_videos:
            self._check_videos()

    def _check_videos(self) -> None:
        for rig, paths, meta in (
            (self.train, self._train_videos, "train_meta.json"),
            (self.test, self._test_videos, "test_meta.json"),
        ):
            for name, p in zip(rig.names, paths):
                if not os.path.isfile(p):
                    raise OSError(f"{p}: stream of camera {name} not found")
                info = probe(p)
                if (info.width, info.height) != (rig.width, rig.height):
                    raise ValueError(
                        f"{p}: video is {info.width}x{info.height} but {os.path.join(self.root, meta)} keys 'w', 'h' "
                        f"say {rig.width}x{rig.height}"
                    )
                if info.frames is not None and info.frames != self.num_frames:
                    raise ValueError(
                        f"{p}: video has {info.frames} frames but {os.path.join(self.root, 'dataset.json')} key "
                        f"'frames' says {self.num_frames}"
                    )

    @property
    def train_videos(self) -> list[str]:
        return list(self._train_videos)

    @property
    def test_videos(self) -> list[str]:
        return list(self._test_videos)

    def load_keyframe(self, t: int, device=None):
        return load_ply_keyframe(self._plys, self.check_frame(t), device)

    def reference_images(self, t: int) -> np.ndarray:
        t = self.check_frame(t)
        meta = os.path.join(self.root, "test_meta.json")
        return np.stack(
            [
                read_image(
                    os.path.join(self.root, "gt_images", n, f"{t:06d}.png"), self.test.width, self.test.height, meta
                )
                for n in self.test.names
            ]
        )

    def _gt(self, t: int) -> dict:
        p = os.path.join(self.root, "gt", f"{t:06d}.npz")
        try:
            z = np.load(p)
        except (OSError, ValueError) as e:
            raise OSError(f"{p}: cannot read the ground truth of frame {t} ({e})") from None
        with z:
            out = {k: np.asarray(z[k]) for k in z.files}
        for key, tail in (("means", 3), ("quats", 4)):
            if key not in out:
                raise ValueError(f"{p}: missing key '{key}'")
            if out[key].ndim != 2 or out[key].shape[1] != tail:
                raise ValueError(f"{p}: key '{key}' has shape {list(out[key].shape)}, expected [N,{tail}]")
        if out["means"].shape[0] != out["quats"].shape[0]:
            raise ValueError(
                f"{p}: key 'quats' has {out['quats'].shape[0]} rows but 'means' has {out['means'].shape[0]}"
            )
        return out

    def ground_truth(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        g = self._gt(self.check_frame(t))
        return g["means"].astype(np.float32), g["quats"].astype(np.float32)

    def ground_truth_visible(self, t: int = 0) -> np.ndarray:
        """bool [N]: Gaussians whose centre some train camera sees at frame ``t`` (default 0)."""
        g = self._gt(self.check_frame(t))
        if "visible" not in g:
            raise ValueError(f"{os.path.join(self.root, 'gt', f'{t:06d}.npz')}: missing key 'visible'")
        return g["visible"].astype(bool)

    def ground_truth_kinds(self) -> dict[str, np.ndarray]:
        """{motion kind: bool [N]} from ``gt/labels.npz`` (kinds: static, rigid, articulated, deforming, entering)."""
        p = os.path.join(self.root, "gt", "labels.npz")
        kinds = self.info.get("motion_kinds", ["static", "rigid", "articulated", "deforming", "entering"])
        try:
            with np.load(p) as z:
                if "kind" not in z.files:
                    raise ValueError(f"{p}: missing key 'kind'")
                code = np.asarray(z["kind"])
        except OSError as e:
            raise OSError(f"{p}: cannot read ({e})") from None
        return {k: code == i for i, k in enumerate(kinds)}
