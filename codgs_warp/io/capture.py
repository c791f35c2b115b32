"""Your own capture: a COLMAP model of the rig and one video per camera, straight from the cameras.

::

    CAPTURE/
      sparse/0/{cameras,images,points3D}.{bin|txt}   the COLMAP model (binary or text; sparse/ itself works too)
      videos/<name>.<mp4|mov|mkv|m4v|avi>            one video per camera
      keyframes/%06d.ply                             optional; usually the keyframe is given apart (--keyframes)

Cameras. Each registered COLMAP image is one camera; its video is ``videos/<name>`` where ``<name>`` is the image
name without its extension (``cam03.png`` -> ``videos/cam03.mp4``; ``cam03/000000.png`` -> ``videos/cam03/000000.mp4``,
else ``videos/cam03.mp4``, else ``videos/000000.mp4``). Images without a video and videos without an image are
left out with a warning; of several images that map to one video (a model over several frames) the first by name
calibrates the camera, with a warning.
Cameras are ordered by name (numbers compared as numbers); ``test_cameras`` (names, or indices into that order)
are held out for evaluation, the first camera by default, and the others stream.

Intrinsics. Every camera must share one image size (COLMAP's ``width``, ``height``; the videos may be of another
resolution of the same aspect ratio, they are resized to it). SIMPLE_PINHOLE and PINHOLE are used as they are;
SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV are undistorted once, during the re-encode, to the pinhole camera
of the same fx, fy, cx, cy and size (pixels the lens did not see are black); the other models are refused with
the reason. Give the model of the raw cameras (what COLMAP's mapper wrote, with its distortion): a keyframe
trained on COLMAP's undistorted images (image_undistorter) lives in the same world frame and aligns with it.

Streams. A video is streamed as it is when it is already what the update needs: low-delay H.264 (only I/P
frames, one reference), I-frames only at the multiples of ``gop`` (frame 0 only by default), the calibrated size
and no distortion. Any other (B-frames, several references, scene cuts, HEVC, distortion, another size) is
re-encoded once, with a progress bar and a one-line notice, into the user cache
(``$CODGS_WARP_CACHE``, see :func:`codgs_warp.io.base.cache_root`), never into the capture folder, which may be
read-only. The reference images of the test cameras are their original frames, transformed the same way (not
the lossy re-encode).
"""

from __future__ import annotations

import functools
import os
import re
import sys
import warnings
from typing import Callable, Sequence

import numpy as np

from ..cameras import CameraRig
from ..codec import check_low_delay, probe
from ..codec.errors import CodecError, CorruptVideoError
from .base import Dataset, cache_root, cache_tag, encode_cached, leave_out_unreadable
from .colmap import CAMERA_MODELS, ColmapModel, find_model, read_model
from .panoptic import load_ply_keyframe, ply_keyframes
from .videos import (
    VIDEO_SUFFIXES,
    FrameTransform,
    SequentialFrames,
    decodable_frames,
    iter_decodable_frames,
    stream_problem,
)

__all__ = ["ColmapDataset", "select_cameras", "natural_key", "is_colmap_capture"]


def natural_key(name: str):
    """Sort key comparing the digit runs of a name as numbers (cam2 before cam10)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def is_colmap_capture(path: str) -> bool:
    """Whether ``path`` holds a COLMAP model (sparse/0 or sparse) and a ``videos`` folder."""
    try:
        d = find_model(path)
    except OSError:
        return False
    return d != os.fspath(path) and os.path.isdir(os.path.join(path, "videos"))


def select_cameras(
    tokens: Sequence[str | int] | None,
    names: Sequence[str],
    where: str,
    *,
    default: Sequence[str] = (),
    left_out: dict[str, str] | None = None,
) -> list[int]:
    """Indices into ``names`` of the cameras ``tokens`` name: each a camera name, or an index into ``names``
    (an int, or a string of digits that is not itself a name). ``default`` (names) when ``tokens`` is None.
    ``ValueError`` naming the unknown entries and the cameras there are; a name in ``left_out`` (camera name -> why it
    was left out, e.g. its video is missing) is refused with that reason rather than as unknown."""
    names = [str(n) for n in names]
    gone = {str(k).lower(): (k, v) for k, v in (left_out or {}).items()}
    if tokens is None:
        tokens = list(default)
    if isinstance(tokens, (str, int)):
        tokens = [tokens]
    out, bad = [], []
    for tok in tokens:
        s = str(tok).strip()
        if s in names:
            i = names.index(s)
        elif s.lower() in [n.lower() for n in names]:
            i = [n.lower() for n in names].index(s.lower())
        elif s.lstrip("-").isdigit() and -len(names) <= int(s) < len(names):
            i = int(s) % len(names)
        elif s.lower() in gone:
            name, why = gone[s.lower()]
            raise ValueError(
                f"{where}: held-out camera {name} is a camera of the capture but {why}; add its video, or hold out "
                f"another camera with --test-cameras (cameras with a video: {', '.join(names[:12])})"
            )
        else:
            bad.append(s)
            continue
        if i not in out:
            out.append(i)
    if bad:
        shown = ", ".join(names[:12]) + (" ..." if len(names) > 12 else "")
        raise ValueError(
            f"{where}: test camera(s) {bad} are neither a camera name nor an index 0..{len(names) - 1} (cameras: "
            f"{shown})"
        )
    return out


def _even(n: float) -> int:
    """``n`` pixels rounded to an even count of at least 16 (yuv420p H.264 needs even sizes)."""
    n = max(16, int(round(n)))
    return n - (n % 2)


class ColmapDataset(Dataset):
    """A capture in the COLMAP layout (see the module docstring).

    Args:
        root: the capture folder.
        test_cameras: held-out cameras, names or indices into the name order (default: the first camera).
        gop: I-frame period of the re-encoded streams (None: frame 0 only); a stream whose I-frames are elsewhere
            is re-encoded.
        crf, preset, x264_params: the re-encode's x264 settings.
        downsample: working resolution as a factor of the COLMAP image size (rounded to even numbers).
        cache_dir: where re-encoded streams go (default: the user cache, :func:`~codgs_warp.io.base.cache_root`).
        progress: progress bars and the one-line notice of a re-encode (on stderr).
        notify: called with each notice instead of writing it to stderr.
    """

    layout = "colmap"

    def __init__(
        self,
        root,
        *,
        test_cameras: Sequence[str | int] | None = None,
        gop: int | None = None,
        crf: float = 20,
        preset: str = "veryfast",
        x264_params=None,
        downsample: float = 1.0,
        cache_dir=None,
        progress: bool = True,
        notify: Callable[[str], None] | None = None,
    ):
        root = os.fspath(root)
        if not downsample > 0:
            raise ValueError(f"{root}: downsample must be positive, got {downsample!r}")
        if gop is not None and (isinstance(gop, bool) or int(gop) != gop or gop < 1):
            raise ValueError(f"{root}: gop must be a positive integer or None, got {gop!r}")
        self.model: ColmapModel = read_model(find_model(root), points=False)
        mpath = self.model.path
        vdir = os.path.join(root, "videos")
        cams, self.left_out = _match_videos(self.model, vdir, self._list_videos(vdir))
        """Camera name -> why it was left out (an image without a video, a video that cannot be opened)."""
        cams, probes = self._readable(cams, test_cameras, root, self.left_out)
        names = [c[0] for c in cams]
        rig, self.colmap_size, transforms, self.distortion = _calibrated_rig(self.model, cams, probes, downsample)
        train_idx, test_idx = _split_cameras(test_cameras, names, root, self.left_out)
        T, fps = _frame_count(cams, [probes[n] for n in names], vdir)
        self._plys = ply_keyframes(os.path.join(root, "keyframes"))
        super().__init__(
            root,
            train=rig.subset(train_idx),
            test=rig.subset(test_idx),
            num_frames=T,
            fps=fps,
            keyframe_indices=[t for t in self._plys if t < T],
        )
        self.downsample = float(downsample)
        self.notes: list[str] = []
        self._sources = {n: c[2] for n, c in zip(names, cams)}
        self._transforms = dict(zip(names, transforms))
        self._encode = dict(
            fps=float(fps),
            gop=None if gop is None else int(gop),
            crf=float(crf),
            preset=preset,
            x264_params=x264_params,
        )
        self._cache_dir = cache_dir
        self._progress = progress
        self._notify = notify
        self._videos: dict[str, str] | None = None
        self._refs: SequentialFrames | None = None
        self.damaged: dict[str, int] = {}
        """Train camera name -> how many of its frames decode, for the videos that are cut or damaged (they drop out
        of the update from that frame)."""
        if self.distortion:
            self._note(_distortion_notice(mpath, self.distortion))

    @staticmethod
    def _readable(cams, test_cameras, root: str, left_out: dict[str, str]):
        """The cameras whose video opens (headers probed), and the probes by name. A video that cannot be opened (cut
        before its index, or damaged) leaves its camera out with a warning naming the file and the problem; a
        held-out camera named by ``test_cameras`` that is unreadable, or no readable camera at all, is an error. The
        cameras left out are added to ``left_out`` (name -> why)."""
        out, probes, bad = [], {}, []
        for c in cams:
            try:
                probes[c[0]] = probe(c[2])
            except CodecError as e:
                bad.append((c, str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__))
                continue
            out.append(c)
        if bad:
            names = [c[0] for c in cams]
            asked = (
                select_cameras(test_cameras, names, root, default=names[:1], left_out=left_out)
                if test_cameras is not None
                else []
            )
            leave_out_unreadable([(names.index(c[0]), msg) for c, msg in bad], names, asked, len(out))
            left_out.update({c[0]: f"its video cannot be opened ({msg})" for c, msg in bad})
        return out, probes

    @staticmethod
    def _list_videos(vdir: str) -> dict[str, str]:
        """Camera name (the path under ``vdir`` without the extension, "/"-separated) -> video file, for every video
        in the folder ``vdir`` and its sub-folders. ``OSError`` when the folder is missing, ``ValueError`` for two
        videos of one name."""
        if not os.path.isdir(vdir):
            raise OSError(
                f"{vdir}: not found; the COLMAP layout needs one video per camera in {vdir} (named as the COLMAP "
                "images)"
            )
        out: dict[str, str] = {}
        for dirpath, _, files in os.walk(vdir):
            for f in files:
                stem, ext = os.path.splitext(f)
                if ext.lower() not in VIDEO_SUFFIXES or f.startswith("."):
                    continue
                rel = os.path.relpath(os.path.join(dirpath, stem), vdir).replace(os.sep, "/")
                if rel in out:
                    raise ValueError(f"{vdir}: two videos for camera {rel}: {os.path.basename(out[rel])} and {f}")
                out[rel] = os.path.join(dirpath, f)
        return out

    def _note(self, msg: str) -> None:
        self.notes.append(msg)
        if self._notify is not None:
            self._notify(msg)
        elif self._progress:
            sys.stderr.write(f"{msg}\n")

    # ------------------------------------------------------------------ streams
    def _cache_folder(self) -> str:
        return cache_root(self.root, self._cache_dir)

    def _streams(self) -> dict[str, str]:
        if self._videos is not None:
            return self._videos
        out, jobs, why = {}, [], []
        checks = os.path.join(self._cache_folder(), "checks")
        for name in self.train.names:
            src, tf = self._sources[name], self._transforms[name]
            reason, n = _stream_reason(src, tf, self.num_frames, self._encode["gop"], checks)
            if n is not None:
                self.damaged[name] = n
                _warn_damaged(src, name, n, self.num_frames)
                if n == 0:
                    continue  # left out of the train rig below
                reason = f"damaged after frame {n - 1}"
            if reason is None:
                out[name] = src
                continue
            why.append(f"{name}: {reason}")
            jobs.append((name, [src], functools.partial(_calibrated_frames, src, tf, self.num_frames)))
        self._drop_undecodable()
        if jobs:
            out.update(self._reencode(jobs, why))
        self._videos = out
        return out

    def _drop_undecodable(self) -> None:
        """Take the train cameras of which no frame decodes out of the train rig (``ValueError`` when that is all)."""
        dead = [n for n in self.train.names if self.damaged.get(n) == 0]
        if dead:
            if len(dead) == self.train.count:
                raise ValueError(
                    f"{self.root}: frame 0 decodes in none of the train cameras' videos "
                    f"({', '.join(self._sources[n] for n in dead[:3])} ...)"
                )
            self.train = self.train.subset([i for i, n in enumerate(self.train.names) if n not in dead])

    def _reencode(self, jobs, why: list[str]) -> dict[str, str]:
        """Re-encode the ``jobs`` (name, sources, frames factory) once into the cache, with a notice saying why
        (``why``: one "name: reason" per job); returns camera name -> the low-delay stream."""
        tag = cache_tag(f"colmap-x{self.downsample:g}", self._encode)
        folder = os.path.join(self._cache_folder(), tag)
        settings = dict(
            self._encode,
            layout="colmap",
            frames=self.num_frames,
            size=[self.train.width, self.train.height],
            transforms={n: self._transforms[n].key() for n, _, _ in jobs},
        )
        gop = self._encode["gop"]
        self._note(
            f"{self.root}: {len(jobs)} of {self.train.count} train videos are re-encoded once to low-delay H.264 "
            f"(I/P frames, one reference, I-frames {'every ' + str(gop) if gop else 'at frame 0 only'}; "
            f"{'; '.join(why[:3])}{' ...' if len(why) > 3 else ''}); kept in {folder}"
        )
        paths = encode_cached(
            jobs,
            folder,
            settings,
            progress=self._progress,
            desc=f"re-encode {os.path.basename(os.path.abspath(self.root))} low delay (once, cached)",
        )
        return {name: p for (name, _, _), p in zip(jobs, paths)}

    @property
    def train_videos(self) -> list[str]:
        s = self._streams()
        return [s[n] for n in self.train.names]

    def train_sources(self) -> tuple[list[str], list[FrameTransform]]:
        """(the train cameras' original videos, each one's transform to the calibrated frame), in rig order: what a
        reader of single frames decodes instead of the low-delay re-encode (:attr:`train_videos`)."""
        return [self._sources[n] for n in self.train.names], [self._transforms[n] for n in self.train.names]

    @property
    def test_videos(self) -> list[str]:
        """The test cameras' original videos (references; they are not streamed)."""
        return [self._sources[n] for n in self.test.names]

    # ------------------------------------------------------------------ content
    def load_keyframe(self, t: int, device=None):
        return load_ply_keyframe(self._plys, self.check_frame(t), device)

    def reference_images(self, t: int) -> np.ndarray:
        """uint8 [C_test,H,W,3]: the test cameras' original frames ``t``, undistorted / resized as the streams."""
        t = self.check_frame(t)
        if self._refs is None:
            self._refs = SequentialFrames(
                [self._sources[n] for n in self.test.names],
                [self._transforms[n] for n in self.test.names],
                self.num_frames,
            )
        return self._refs.get(t)

    def missing_references(self, t: int) -> list[int]:
        """Indices of the test cameras whose video has ended by frame ``t`` (cut or damaged: no reference there)."""
        return [] if self._refs is None else self._refs.missing(t)


def _param_names(model: str) -> tuple[str, ...]:
    """The parameter names of the COLMAP camera model ``model``, in its order."""
    return CAMERA_MODELS[model][1]


def _match_videos(
    model: ColmapModel, vdir: str, videos: dict[str, str]
) -> tuple[list[tuple[str, object, str]], dict[str, str]]:
    """The cameras of the capture, (name, COLMAP image, video path) sorted by name, and the cameras left out (name ->
    why): each registered image paired with its video in ``videos`` (camera name -> path, of the folder ``vdir``;
    see the module docstring), the first image by name calibrating a camera that several map to. Warns about those
    several, the images without a video and the videos without an image; ``OSError`` without a video at all,
    ``ValueError`` when no image has one."""
    mpath = model.path
    if not videos:
        raise OSError(f"{vdir}: holds no video ({', '.join(VIDEO_SUFFIXES)})")
    cams = []  # (name, image, video)
    used: dict[str, str] = {}
    dupes: dict[str, list[str]] = {}
    missing = []
    for im in sorted(model.images.values(), key=lambda im: natural_key(im.name)):
        stem = os.path.splitext(im.name)[0].replace("\\", "/")
        cands = [stem, stem.split("/")[0], os.path.basename(stem)]
        key = next((c for c in cands if c in videos), None)
        if key is None:
            missing.append(im.name)
            continue
        # several images of one camera (a model over several frames): the first by name calibrates it
        if key in used:
            dupes.setdefault(key, []).append(im.name)
            continue
        used[key] = im.name
        cams.append((key, im, videos[key]))
    left_out = {
        os.path.basename(os.path.splitext(m)[0]): f"its video is missing (no videos/"
        f"{os.path.basename(os.path.splitext(m)[0])}.mp4, .mov or .mkv for COLMAP image {m})"
        for m in missing
    }
    if not cams:
        raise ValueError(
            f"{mpath}: none of its {len(model.images)} images "
            f"({', '.join(sorted(im.name for im in model.images.values())[:4])} ...) has a video in {vdir} "
            f"({', '.join(sorted(videos)[:4])} ...); name each video as its COLMAP image without the extension"
        )
    _warn_unmatched(mpath, vdir, videos, used, dupes, missing)
    cams.sort(key=lambda c: natural_key(c[0]))
    return cams, left_out


def _warn_unmatched(
    mpath: str, vdir: str, videos: dict[str, str], used: dict[str, str], dupes: dict[str, list[str]], missing: list
) -> None:
    """The warnings of :func:`_match_videos`: videos that several COLMAP images map to (``dupes``: video -> the images
    after the first, ``used``: video -> the first), images without a video (``missing``) and videos of no image."""
    if dupes:
        shown = "; ".join(
            f"{used[k]} and {', '.join(v[:2])}{' ...' if len(v) > 2 else ''} -> {os.path.basename(videos[k])}"
            for k, v in list(dupes.items())[:3]
        )
        warnings.warn(
            f"{mpath}: {len(dupes)} video(s) match several COLMAP images "
            f"({shown}{' ...' if len(dupes) > 3 else ''}); each camera is calibrated by its first image by name "
            "(a model of one frame of the rig, one image per camera, calibrates each as you mean it)"
        )
    if missing:
        warnings.warn(
            f"{mpath}: {len(missing)} COLMAP image(s) have no video in {vdir} and are left out: "
            f"{', '.join(missing[:6])}"
            + (" ..." if len(missing) > 6 else "")
            + "; to stream them, add their videos named as the images (cam03.png -> videos/cam03.mp4)"
        )
    extra = sorted(set(videos) - set(used), key=natural_key)
    if extra:
        warnings.warn(
            f"{vdir}: {len(extra)} video(s) are not in the COLMAP model and are left out: {', '.join(extra[:6])}; "
            "to stream them, name each as its COLMAP image without the extension"
        )


def _calibrated_rig(
    model: ColmapModel, cams, probes: dict, downsample: float
) -> tuple[CameraRig, tuple[int, int], list[FrameTransform], dict[str, str]]:
    """(the rig of ``cams`` at the working size, the COLMAP image size (W, H), each camera's transform from its video
    to the calibrated frame, the distortion of the cameras that have one: name -> its model and parameters). The
    working size is the COLMAP size times ``downsample`` in even pixels (yuv420p H.264), K follows the resize.
    ``ValueError`` for cameras of different image sizes."""
    mpath = model.path
    sizes = {(model.cameras[im.camera_id].width, model.cameras[im.camera_id].height) for _, im, _ in cams}
    if len(sizes) > 1:
        raise ValueError(
            f"{mpath}: the cameras have different image sizes {sorted(sizes)}; all cameras of a capture must share "
            "one size"
        )
    Wc, Hc = sizes.pop()
    W, H = _even(Wc * downsample), _even(Hc * downsample)  # yuv420p H.264 needs even sizes (K follows the resize)
    Ks, Vs, transforms = [], [], []
    distortion: dict[str, str] = {}
    for name, im, video in cams:
        Kw, tf, dist = _calibrated_camera(model, im, video, probes[name], (Wc, Hc), (W, H))
        if dist is not None:
            distortion[name] = dist
        transforms.append(tf)
        Ks.append(Kw)
        Vs.append(im.viewmat)
    names = [c[0] for c in cams]
    rig = CameraRig.from_arrays(Ks=np.stack(Ks), viewmats=np.stack(Vs), width=W, height=H, names=names, where=mpath)
    return rig, (Wc, Hc), transforms, distortion


def _calibrated_camera(model: ColmapModel, im, video: str, info, colmap_size, size):
    """(K [3,3] at the working ``size`` (W, H), the transform of the video's pictures (``info``: its probe) to the
    calibrated frame: resized, and undistorted to the pinhole camera of the same fx, fy, cx, cy where the COLMAP
    camera has a distortion; that distortion in words, or None). ``ValueError`` for a camera model that cannot be
    undistorted and for a video of another aspect ratio than its COLMAP camera (``colmap_size``)."""
    (Wc, Hc), (W, H) = colmap_size, size
    cam = model.cameras[im.camera_id]
    try:
        dist = cam.opencv_distortion()
    except ValueError as e:
        raise ValueError(f"{model.path}: {e} (image {im.name})") from None
    aspect_v, aspect_c = info.width / info.height, Wc / Hc
    if abs(aspect_v / aspect_c - 1) > 0.01:
        raise ValueError(
            f"{video}: video is {info.width}x{info.height} but COLMAP camera {cam.camera_id} (image {im.name}) "
            f"is {Wc}x{Hc}: not the same aspect ratio, so the calibration does not describe this video "
            "(cropped or another camera?)"
        )
    K = cam.K
    Kw = K.copy()
    Kw[0] *= W / Wc
    Kw[1] *= H / Hc
    Kw[2] = [0.0, 0.0, 1.0]
    if dist is None:
        return Kw, FrameTransform((info.width, info.height), (W, H)), None
    Ksrc = K.copy()
    Ksrc[0] *= info.width / Wc
    Ksrc[1] *= info.height / Hc
    Ksrc[2] = [0.0, 0.0, 1.0]
    tf = FrameTransform((info.width, info.height), (W, H), K_src=Ksrc, distortion=dist, K_dst=Kw)
    desc = f"{cam.model} " + ", ".join(
        f"{p}={v:.4g}" for p, v in zip(_param_names(cam.model), cam.params) if p not in ("f", "fx", "fy", "cx", "cy")
    )
    return Kw, tf, desc


def _frame_count(cams, infos, vdir: str) -> tuple[int, float]:
    """(frames T, fps) of the capture: the fewest of its videos' frames (counted by decoding where the container does
    not say; a warning when they disagree), and the first frame rate a video states (else 30)."""
    counts = [i.frames for i in infos]
    if any(c is None for c in counts):
        counts = [c if c is not None else check_low_delay(v).frames for c, (_, _, v) in zip(counts, cams)]
    T = min(counts)
    if len(set(counts)) > 1:
        warnings.warn(
            f"{vdir}: the videos disagree on frame count ({min(counts)}..{max(counts)}); using the first {T} "
            "frames (--frames N streams fewer)"
        )
    fps = next((i.fps for i in infos if i.fps), 30.0)
    return T, fps


def _stream_reason(src: str, tf: FrameTransform, frames: int, gop, checks: str) -> tuple[str | None, int | None]:
    """(why the video ``src`` cannot stream as it is, or None; how many of its frames decode where it is cut or
    damaged, else None): its transform to the calibrated frame, or what :func:`~codgs_warp.io.videos.stream_problem`
    finds against ``frames`` and ``gop`` (cached under ``checks``)."""
    reason = tf.describe() if not tf.identity else None
    found: dict = {}
    n = None
    try:
        problem = stream_problem(src, frames=frames, gop=gop, check_cache=checks, found=found)
        reason = reason or problem
        if found.get("frames", frames) < frames:
            n = found["frames"]  # the container lists more frames than the file holds: cut
    except CorruptVideoError:  # damaged or cut: the frames that decode stream, the camera drops out after them
        n = decodable_frames(src)
    return reason, n


def _warn_damaged(src: str, name: str, n: int, frames: int) -> None:
    """Warn that frame ``n`` of camera ``name``'s video ``src`` does not decode (its index lists ``frames``)."""
    warnings.warn(
        f"{src}: frame {n} does not decode (the file is cut or damaged; its index lists {frames} "
        "frames); "
        + (f"camera {name} streams frames 0..{n - 1}" if n else f"no frame decodes, camera {name} is left out")
    )


def _calibrated_frames(src: str, tf: FrameTransform, frames: int):
    """The first ``frames`` decodable pictures of the video ``src``, each through ``tf`` (uint8 [H,W,3])."""
    for t, img in enumerate(iter_decodable_frames(src)):
        if t >= frames:
            break
        yield tf(img)


def _split_cameras(test_cameras, names: list[str], root: str, left_out: dict[str, str]) -> tuple[list[int], list[int]]:
    """(train, test) camera indices into ``names``: ``test_cameras`` held out (default the first camera; see
    :func:`select_cameras`), the others streaming. ``ValueError`` when none is left to stream."""
    test_idx = select_cameras(test_cameras, names, root, default=names[:1], left_out=left_out)
    if len(test_idx) >= len(names):
        raise ValueError(f"{root}: every camera ({len(names)}) is a test camera; at least one must stream")
    return [i for i in range(len(names)) if i not in test_idx], test_idx


def _distortion_notice(mpath: str, distortion: dict[str, str]) -> str:
    """The notice that the cameras of ``distortion`` (name -> the distortion in words) are undistorted once."""
    return (
        f"{mpath}: {len(distortion)} camera(s) with lens distortion "
        f"({next(iter(distortion.values()))} ...) are "
        "undistorted once to the pinhole camera of the same fx, fy, cx, cy"
    )
