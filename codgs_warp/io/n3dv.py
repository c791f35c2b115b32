"""The N3DV (Neural 3D Video, Li et al. 2022) layout: LLFF poses and one video per camera.

::

    ROOT/
      poses_bounds.npy   float [C,17]: per camera (sorted camXX.mp4 order) a 3x5 matrix, row-major, then 2 bounds
      cam00.mp4 ...      one video per camera (original 2704x2028, 30 fps); cam00 is the held-out test camera
      keyframes/%06d.ply optional keyframe source (e.g. a 3DGS trained on frame 0 at the working resolution)

LLFF pose rows. The 3x5 matrix is ``[c0 c1 c2 | t | hwf]``: columns c0, c1, c2 are the camera's axes in the
world (a camera-to-world rotation) in LLFF's order (x down, y right, z backwards, i.e. [down, right, back]),
``t`` the camera centre in the world, and ``hwf = (H, W, focal)`` in pixels at the original resolution. LLFF
writes them from COLMAP's OpenCV camera-to-world [right, down, forward] as ``[c1, c0, -c2]`` (imgs2poses);
so the OpenCV camera-to-world rotation is ``[c1, c0, -c2]`` again (swap the first two columns and negate the
third; the determinant stays +1), and ``w2c = inv([[c1 c0 -c2 | t], [0 0 0 1]])``. Intrinsics: fx = fy = focal,
principal point at the image centre, scaled by the downsampling factor (pixel-corner convention, as
:meth:`CameraRig.resized`). The world frame and its units are the dataset's own (COLMAP's, arbitrary scale).

Streams. At ``downsample`` != 1 (default 0.5: N3DV evaluated at 1352x1014) every camera is decoded, resized
(``cv2.INTER_AREA``) and re-encoded once as low delay; at 1 a camera's file is used as it is when it is already
low delay (only I/P frames, one reference; checked by decoding its frame types once) and re-encoded otherwise.
Re-encoded streams go to the user cache, ``<cache>/datasets/<name>-<hash>/n3dv-<settings>/camXX.mp4``
(:func:`codgs_warp.io.base.cache_root`). The reference images of the test camera are its original video's
frames, resized (not the lossy re-encode).
"""

from __future__ import annotations

import os
import re
import sys
import warnings

import cv2
import numpy as np

from ..cameras import CameraRig
from ..codec import check_low_delay, probe
from ..codec.errors import CodecError, CorruptVideoError
from .base import Dataset, cache_root, cache_tag, encode_cached, leave_out_unreadable
from .capture import select_cameras
from .panoptic import load_ply_keyframe, ply_keyframes
from .videos import decodable_frames, iter_decodable_frames, stream_problem

__all__ = ["N3DVDataset", "read_poses_bounds", "write_poses_bounds", "llff_to_opencv", "opencv_to_llff"]

_CAM = re.compile(r"^cam(\d+)\.mp4$", re.IGNORECASE)


def llff_to_opencv(R_llff: np.ndarray) -> np.ndarray:
    """LLFF camera-to-world rotation [...,3,3] (columns down, right, back) -> OpenCV (right, down, forward)."""
    R = np.asarray(R_llff, dtype=np.float64)
    return np.stack([R[..., :, 1], R[..., :, 0], -R[..., :, 2]], axis=-1)


def opencv_to_llff(R_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world rotation [...,3,3] -> LLFF's (the inverse of :func:`llff_to_opencv`)."""
    R = np.asarray(R_cv, dtype=np.float64)
    return np.stack([R[..., :, 1], R[..., :, 0], -R[..., :, 2]], axis=-1)


def write_poses_bounds(path, rig: CameraRig, bounds) -> None:
    """Write ``rig`` as LLFF ``poses_bounds.npy`` rows; ``bounds`` [C,2] near/far depths.

    The rig must be representable: fx == fy and the principal point at the image centre (else ``ValueError``).
    """
    path = os.fspath(path)
    C = rig.count
    bounds = np.broadcast_to(np.asarray(bounds, dtype=np.float64), (C, 2))
    rows = np.zeros((C, 17))
    for c in range(C):
        K = rig.Ks[c]
        if (
            abs(K[0, 0] - K[1, 1]) > 1e-9 * K[0, 0]
            or abs(K[0, 2] - rig.width / 2) > 1e-9
            or abs(K[1, 2] - rig.height / 2) > 1e-9
            or abs(K[0, 1]) > 1e-12
        ):
            raise ValueError(
                f"{path}: camera {rig.names[c]} has K {K.tolist()}; LLFF needs fx = fy and the principal point at the "
                "centre"
            )
        c2w = np.linalg.inv(rig.viewmats[c])
        P = np.zeros((3, 5))
        P[:, :3] = opencv_to_llff(c2w[:3, :3])
        P[:, 3] = c2w[:3, 3]
        P[:, 4] = [rig.height, rig.width, K[0, 0]]
        rows[c, :15] = P.ravel()
        rows[c, 15:] = bounds[c]
    np.save(path, rows)


def read_poses_bounds(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read LLFF ``poses_bounds.npy`` -> (viewmats [C,4,4] OpenCV world->camera, hwf [C,3] (H, W, focal),
    bounds [C,2], c2w_llff [C,3,4]).

    Raises ``ValueError`` naming the file and the field for a wrong shape, non-finite values, a rotation block
    that is not a rotation, a non-positive H/W/focal or bounds that are not 0 < near < far.
    """
    path = os.fspath(path)
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read as a .npy array ({e})") from None
    if a.ndim != 2 or a.shape[1] != 17 or a.shape[0] == 0:
        raise ValueError(f"{path}: array has shape {list(a.shape)}, expected [C,17] LLFF rows (3x5 pose + 2 bounds)")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: rows hold NaN or Inf")
    P = a[:, :15].reshape(-1, 3, 5)
    bounds = a[:, 15:]
    hwf = P[:, :, 4]
    for c in range(a.shape[0]):
        R = P[c, :, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise ValueError(f"{path}: row {c} field 'pose' (3x3 rotation block) is not a rotation")
        if not np.all(hwf[c] > 0):
            raise ValueError(f"{path}: row {c} field 'hwf' is {hwf[c].tolist()}; H, W and focal must be positive")
        if not 0 <= bounds[c, 0] < bounds[c, 1]:
            raise ValueError(f"{path}: row {c} field 'bounds' is {bounds[c].tolist()}, expected 0 <= near < far")
    R_cv = llff_to_opencv(P[:, :, :3])
    c2w = np.tile(np.eye(4), (a.shape[0], 1, 1))
    c2w[:, :3, :3] = R_cv
    c2w[:, :3, 3] = P[:, :, 3]
    V = np.linalg.inv(c2w)
    V[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return V, hwf, bounds, P[:, :, :4].copy()


def _even(n: float) -> int:
    """``n`` pixels rounded to an even count of at least 2 (yuv420p H.264 needs even sizes)."""
    n = max(2, int(round(n)))
    return n - (n % 2)


def _videos_and_poses(root: str, pb: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(the ``camXX.mp4`` files of ``root`` in camera order, and the rows of ``pb`` as :func:`read_poses_bounds` reads
    them: w2c [C,4,4], hwf [C,3], bounds [C,2]). ``OSError`` without a video, ``ValueError`` when the rows and the
    videos disagree in number."""
    videos = sorted((f for f in os.listdir(root) if _CAM.match(f)), key=lambda f: int(_CAM.match(f).group(1)))
    if not videos:
        raise OSError(f"{root}: holds no camXX.mp4 videos")
    V, hwf, bounds, _ = read_poses_bounds(pb)
    if V.shape[0] != len(videos):
        raise ValueError(
            f"{pb}: {V.shape[0]} pose rows but {len(videos)} camXX.mp4 videos in {root}; every camera needs one row"
        )
    return videos, V, hwf, bounds


def _working_rig(pb: str, V, hwf, names, paths, infos, downsample: float):
    """(the rig of the cameras ``names`` at the working size, the videos' size (W0, H0)): pinhole cameras of focal
    ``hwf[:, 2]`` (pixels) and the principal point at the centre, scaled by ``downsample`` to even sizes. ``V``,
    ``hwf``, ``paths`` and ``infos`` (the probes of ``paths``) have one row per camera of ``names``: the videos that
    open. ``ValueError`` for cameras of different sizes and a video of another size than its row says."""
    H0, W0 = int(round(hwf[0, 0])), int(round(hwf[0, 1]))
    for c, (p, info) in enumerate(zip(paths, infos)):
        h, w = int(round(hwf[c, 0])), int(round(hwf[c, 1]))
        if (h, w) != (H0, W0):
            raise ValueError(
                f"{pb}: row {c} field 'hwf' says {w}x{h} but row 0 says {W0}x{H0}; all cameras must share one size"
            )
        if (info.width, info.height) != (w, h):
            raise ValueError(f"{p}: video is {info.width}x{info.height} but {pb} row {c} field 'hwf' says {w}x{h}")
    f = hwf[:, 2]
    K0 = np.zeros((len(names), 3, 3))
    K0[:, 0, 0] = f
    K0[:, 1, 1] = f
    K0[:, 0, 2] = W0 / 2
    K0[:, 1, 2] = H0 / 2
    K0[:, 2, 2] = 1.0
    full = CameraRig.from_arrays(Ks=K0, viewmats=V, width=W0, height=H0, names=names, where=pb)
    W, H = _even(W0 * downsample), _even(H0 * downsample)
    if (W, H) != (W0, H0):
        Ks = full.Ks.copy()
        Ks[:, 0, :] *= W / W0
        Ks[:, 1, :] *= H / H0
        Ks[:, 2, :] = [0.0, 0.0, 1.0]
        full = CameraRig(Ks=Ks, viewmats=full.viewmats, width=W, height=H, names=full.names)
    return full, (W0, H0)


def _frame_count(root: str, infos) -> int | None:
    """The fewest frames the videos' containers state (a warning when they disagree), or None when none states it."""
    counts = [i.frames for i in infos]
    known = [c for c in counts if c is not None]
    T = min(known) if known else None
    if known and len(set(known)) > 1:
        warnings.warn(
            f"{root}: the videos disagree on frame count ({min(known)}..{max(known)}); using the first {T} frames"
        )
    return T


class N3DVDataset(Dataset):
    """An N3DV-layout dataset (see the module docstring).

    Args:
        root: the dataset folder.
        downsample: resolution factor (default 0.5); the working size is rounded to even numbers.
        test_cameras: the held-out cameras, names or indices into the camXX order (default ``("cam00",)``).
        gop, crf, preset, x264_params: settings of the low-delay re-encoding.
        cache_dir: where re-encoded streams go; progress: show a progress bar while encoding.
    """

    layout = "n3dv"

    def __init__(
        self,
        root,
        *,
        downsample: float = 0.5,
        test_cameras=("cam00",),
        gop: int | None = None,
        crf: float = 20,
        preset: str = "veryfast",
        x264_params=None,
        cache_dir=None,
        progress: bool = True,
    ):
        root = os.fspath(root)
        pb = os.path.join(root, "poses_bounds.npy")
        if not os.path.isfile(pb):
            raise OSError(f"{pb}: not found")
        if not downsample > 0:
            raise ValueError(f"{root}: downsample must be positive, got {downsample!r}")
        videos, V, hwf, bounds = _videos_and_poses(root, pb)
        names = [os.path.splitext(v)[0].lower() for v in videos]
        paths = [os.path.join(root, v) for v in videos]
        keep, infos = self._readable(names, paths, test_cameras, root)
        if len(keep) < len(names):  # a video that cannot be opened leaves its camera (and its pose row) out
            names, paths = [names[i] for i in keep], [paths[i] for i in keep]
            V, hwf, bounds = V[keep], hwf[keep], bounds[keep]
        full, (W0, H0) = _working_rig(pb, V, hwf, names, paths, infos, downsample)
        test_idx = select_cameras(test_cameras, names, root)  # names (camXX) or indices into the camXX order
        if len(test_idx) >= len(names):
            raise ValueError(f"{root}: every camera ({len(names)}) is a test camera; at least one must stream")
        train_idx = [i for i in range(len(names)) if i not in test_idx]
        T = _frame_count(root, infos)
        fps = next((i.fps for i in infos if i.fps), 30.0)
        self._plys = ply_keyframes(os.path.join(root, "keyframes"))
        super().__init__(
            root,
            train=full.subset(train_idx),
            test=full.subset(test_idx),
            num_frames=T if T is not None else 0,
            fps=fps,
            keyframe_indices=[t for t in self._plys if T is None or t < T],
        )
        if T is None:
            self.num_frames = min(check_low_delay(p).frames for p in paths)
        self.bounds = bounds
        self.downsample = float(downsample)
        self.source_size = (W0, H0)
        self._sources = dict(zip(names, paths))
        self._encode = dict(fps=float(fps), gop=gop, crf=float(crf), preset=preset, x264_params=x264_params)
        self._cache_dir = cache_dir
        self._progress = progress
        self._videos: dict[str, str] | None = None
        self._ref_reader = None
        self._ref_ended: dict[int, int] = {}
        self.damaged: dict[str, int] = {}
        """Camera name -> how many of its frames decode, for the videos that are cut or damaged."""
        # one-line notices (a re-encode: why and where), also written to stderr with progress
        self.notes: list[str] = []

    @staticmethod
    def _readable(names, paths, test_cameras, root: str):
        """(indices of the cameras whose video opens, their probes). One that cannot be opened (cut before its index,
        damaged) is left out with a warning naming the file; an unreadable held-out camera is an error."""
        keep, infos, bad = [], [], []
        for i, p in enumerate(paths):
            try:
                infos.append(probe(p))
                keep.append(i)
            except CodecError as e:
                bad.append((i, str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__))
        if bad:
            leave_out_unreadable(bad, names, select_cameras(test_cameras, names, root), len(keep))
        return keep, infos

    # ------------------------------------------------------------------ streams
    def _frames(self, name: str):
        """Frames of camera ``name`` at the working size (first ``num_frames``; fewer where the file is cut or
        damaged), uint8 [H,W,3]."""
        W, H = self.train.width, self.train.height
        for t, img in enumerate(iter_decodable_frames(self._sources[name])):
            if t >= self.num_frames:
                break
            if img.shape[:2] != (H, W):
                img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
            yield img

    def train_sources(self) -> tuple[list[str], list]:
        """(the train cameras' own files, each one's resize to the working size), in rig order: what a reader of
        single frames decodes instead of the low-delay re-encode (:attr:`train_videos`)."""
        W, H = self.train.width, self.train.height

        def fit(img):
            return img if img.shape[:2] == (H, W) else cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)

        return [self._sources[n] for n in self.train.names], [fit] * self.train.count

    def _problem(self, name: str) -> str | None:
        """Why camera ``name``'s file cannot stream as it is (None: it can); see
        :func:`codgs_warp.io.videos.stream_problem`.
        A cut or damaged file is recorded in :attr:`damaged` (warned): the frames that decode stream."""
        src = self._sources[name]
        found: dict = {}
        n = None
        try:
            problem = stream_problem(
                src,
                frames=self.num_frames,
                gop=self._encode["gop"],
                check_cache=os.path.join(cache_root(self.root, self._cache_dir), "checks"),
                found=found,
            )
            if found.get("frames", self.num_frames) < self.num_frames:
                n = found["frames"]
        except CorruptVideoError:
            n = decodable_frames(src)
        if n is not None:
            self.damaged[name] = n
            if n:
                consequence = f"camera {name} streams frames 0..{n - 1}"
            elif name in self.test.names:
                consequence = f"no frame decodes, held-out camera {name} has no reference"
            else:
                consequence = f"no frame decodes, camera {name} is left out"
            warnings.warn(
                f"{src}: frame {n} does not decode (the file is cut or damaged; its index lists {self.num_frames} "
                f"frames); {consequence}"
            )
            return f"damaged after frame {n - 1}" if n else None
        if (self.train.width, self.train.height) != self.source_size:
            return f"resized {self.source_size[0]}x{self.source_size[1]} -> {self.train.width}x{self.train.height}"
        return problem

    def _streams(self) -> dict[str, str]:
        if self._videos is None:
            out, jobs, why = {}, [], []
            for name in list(self.train.names) + list(self.test.names):
                problem = self._problem(name)
                # nothing decodes: a train camera leaves the rig below, a test camera has
                if self.damaged.get(name) == 0:
                    if name in self.test.names:  # no reference (missing_references)
                        out[name] = self._sources[name]
                    continue
                if problem is None:
                    out[name] = self._sources[name]
                else:
                    why.append(f"{name}: {problem}")
                    jobs.append((name, [self._sources[name]], lambda name=name: self._frames(name)))
            dead = [n for n in self.train.names if self.damaged.get(n) == 0]
            if dead:
                if len(dead) == self.train.count:
                    raise ValueError(f"{self.root}: frame 0 decodes in none of the train cameras' videos")
                self.train = self.train.subset([i for i, n in enumerate(self.train.names) if n not in dead])
            if jobs:
                tag = cache_tag(f"n3dv-x{self.downsample:g}", self._encode)
                folder = os.path.join(cache_root(self.root, self._cache_dir), tag)
                settings = dict(
                    self._encode,
                    layout="n3dv",
                    downsample=self.downsample,
                    frames=self.num_frames,
                    size=[self.train.width, self.train.height],
                )
                gop = self._encode["gop"]
                self.notes.append(
                    f"{self.root}: {len(jobs)} of {len(self._sources)} videos are re-encoded once to low-delay H.264 "
                    f"(I/P frames, one reference, I-frames {'every ' + str(gop) if gop else 'at frame 0 only'}; "
                    f"{'; '.join(why[:3])}{' ...' if len(why) > 3 else ''}); kept in {folder}"
                )
                if self._progress:
                    sys.stderr.write(self.notes[-1] + "\n")
                paths = encode_cached(
                    jobs,
                    folder,
                    settings,
                    progress=self._progress,
                    desc=f"re-encode {os.path.basename(os.path.abspath(self.root))} low delay (once, cached)",
                )
                out.update({name: p for (name, _, _), p in zip(jobs, paths)})
            self._videos = out
        return self._videos

    @property
    def train_videos(self) -> list[str]:
        s = self._streams()
        return [s[n] for n in self.train.names]

    @property
    def test_videos(self) -> list[str]:
        s = self._streams()
        return [s[n] for n in self.test.names]

    # ------------------------------------------------------------------ content
    def load_keyframe(self, t: int, device=None):
        return load_ply_keyframe(self._plys, self.check_frame(t), device)

    def reference_images(self, t: int) -> np.ndarray:
        """uint8 [C_test,H,W,3]: the test cameras' original frames ``t`` at the working size (decoded in order;
        a backwards request restarts the decoders)."""
        t = self.check_frame(t)
        if self._ref_reader is None or self._ref_reader[0] > t + 1:  # [next frame, decoders, last frames]
            self._ref_reader = [0, [self._frames(n) for n in self.test.names], None]
        state = self._ref_reader
        blank = np.zeros((self.test.height, self.test.width, 3), np.uint8)
        while state[0] <= t:
            frames = []
            for c, it in enumerate(state[1]):
                f = next(it, None)
                if f is None:  # the video is cut or damaged here: black from now on, no metrics (missing_references)
                    self._ref_ended.setdefault(c, state[0])
                    f = blank
                frames.append(f)
            state[2] = frames
            state[0] += 1
        return np.stack(state[2])

    def missing_references(self, t: int) -> list[int]:
        """Indices of the test cameras whose video has ended by frame ``t`` (cut or damaged: no reference there)."""
        return sorted(c for c, e in self._ref_ended.items() if e <= int(t))
