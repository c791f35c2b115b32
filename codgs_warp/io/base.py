"""The :class:`Dataset` every layout returns, and helpers shared by the layouts (validation, video cache)."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import numpy as np

from ..cameras import CameraRig

__all__ = ["Dataset", "cache_root", "cache_tag", "encode_cached", "load_json", "require", "user_cache_dir"]


def load_json(path: str) -> dict:
    """Read a JSON object; a missing file raises ``OSError``, invalid JSON or a non-object ``ValueError``."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    except OSError as e:
        raise OSError(f"{path}: cannot read ({e.strerror or e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def require(data: dict, key: str, path: str):
    """``data[key]``, or ``ValueError`` naming the file and the missing key."""
    if key not in data:
        raise ValueError(f"{path}: missing key '{key}'")
    return data[key]


class Dataset:
    """A multi-view dataset opened by :func:`codgs_warp.io.open_dataset` (docs/INTERFACES.md "Datasets").

    Attributes:
        root: the dataset folder.
        layout: "synthetic" | "panoptic" | "n3dv".
        train: :class:`~codgs_warp.cameras.CameraRig` of the input cameras; test: the held-out cameras.
        num_frames: T; fps: frames per second.
        keyframe_indices: frames with a keyframe available (sorted).
        has_ground_truth: True for synthetic datasets.
        background: RGB in [0,1] the scene is composited on (black unless the layout says otherwise).

    ``train_videos`` / ``test_videos`` are properties: layouts that must (re-)encode streams do it on first access
    and cache the result (see each layout's docstring for where).
    """

    layout: str = ""

    def __init__(
        self,
        root: str,
        *,
        train: CameraRig,
        test: CameraRig,
        num_frames: int,
        fps: float,
        keyframe_indices: Sequence[int] = (),
        has_ground_truth: bool = False,
        background=(0.0, 0.0, 0.0),
    ):
        self.root = root
        self.train = train
        self.test = test
        self.num_frames = int(num_frames)
        self.fps = float(fps)
        self.keyframe_indices = sorted(int(i) for i in keyframe_indices)
        self.has_ground_truth = bool(has_ground_truth)
        self.background = tuple(float(v) for v in background)

    # ------------------------------------------------------------------ streams
    @property
    def train_videos(self) -> list[str]:
        """One low-delay H.264 file per train camera, in rig order."""
        raise NotImplementedError

    @property
    def test_videos(self) -> list[str] | None:
        """One video per test camera (rig order), or None where the layout has none."""
        return None

    # ------------------------------------------------------------------ content
    def load_keyframe(self, t: int, device=None):
        """The keyframe :class:`~codgs_warp.gaussians.Gaussians` of frame ``t`` on ``device``, or None if frame
        ``t`` has none."""
        return None

    def reference_images(self, t: int) -> np.ndarray | None:
        """uint8 [C_test,H,W,3] the held-out views at frame ``t``, or None where unavailable."""
        return None

    def ground_truth(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(means [N,3] float32 metres, quats [N,4] float32 wxyz) of frame ``t`` in keyframe order (synthetic only)."""
        raise ValueError(f"{self.root}: the {self.layout} layout has no ground truth")

    def ground_truth_visible(self) -> np.ndarray | None:
        """bool [N]: Gaussians seen by some train camera at frame 0 (synthetic only)."""
        raise ValueError(f"{self.root}: the {self.layout} layout has no ground truth")

    def check_frame(self, t: int) -> int:
        """``t`` as an int, or ``ValueError`` when it is outside 0..num_frames-1."""
        t = int(t)
        if not 0 <= t < self.num_frames:
            raise ValueError(f"{self.root}: frame {t} outside 0..{self.num_frames - 1}")
        return t

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={self.root!r}, layout={self.layout!r}, train={self.train.count} cameras, "
            f"test={self.test.count} cameras, {self.train.width}x{self.train.height}, frames={self.num_frames}, "
            f"fps={self.fps:g}, keyframes={self.keyframe_indices[:8]}{'...' if len(self.keyframe_indices) > 8 else ''})"
        )


# ---------------------------------------------------------------------------------------------------------
# the encoded-video cache


def leave_out_unreadable(
    bad: Sequence[tuple[int, str]], names: Sequence[str], held_out: Sequence[int], readable: int
) -> None:
    """The verdict on the videos that cannot be opened: ``bad`` (camera index, problem) pairs of the cameras ``names``.
    An unreadable held-out camera (an index in ``held_out``) or no ``readable`` video at all is an error; every other
    unreadable camera is left out with a warning naming it."""
    for i, msg in bad:
        if i in held_out:
            raise ValueError(f"{msg} (the video of held-out camera {names[i]}: choose another with --test-cameras)")
    if not readable:
        raise ValueError(f"{bad[0][1]}; none of the {len(names)} videos can be read")
    for i, msg in bad:
        warnings.warn(f"{msg}; camera {names[i]} is left out (replace its video to stream it)", stacklevel=3)


def user_cache_dir() -> str:
    """``$CODGS_WARP_CACHE``, else ``$XDG_CACHE_HOME/codgs_warp``, else ``~/.cache/codgs_warp``."""
    if os.environ.get("CODGS_WARP_CACHE"):
        return os.environ["CODGS_WARP_CACHE"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "codgs_warp")


def _write_problem(folder: str) -> str | None:
    """Why files cannot be created in ``folder`` (created if missing), or None when they can."""
    try:
        os.makedirs(folder, exist_ok=True)
        fd, p = tempfile.mkstemp(dir=folder, prefix=".probe")
        os.close(fd)
        os.unlink(p)
        return None
    except OSError as e:
        return e.strerror or str(e)


def cache_root(root: str, cache_dir: str | None = None) -> str:
    """Where encoded streams of the dataset at ``root`` are cached: ``cache_dir`` if given, else
    ``<user cache>/datasets/<name>-<hash of the absolute path>`` (see :func:`user_cache_dir`): never inside the
    dataset folder, which may be read-only or shared."""
    if cache_dir is not None:
        return os.fspath(cache_dir)
    digest = hashlib.sha1(os.path.abspath(root).encode()).hexdigest()[:12]
    return os.path.join(user_cache_dir(), "datasets", f"{os.path.basename(os.path.abspath(root))}-{digest}")


def cache_tag(prefix: str, encode: dict) -> str:
    """Cache folder name of the encoder settings ``encode`` (keys gop, crf, preset, x264_params) after ``prefix``:
    ``<prefix>-g<gop>-crf<crf>-<preset>``, plus a hash of the x264 options when there are any."""
    tag = f"{prefix}-g{encode['gop'] or 0}-crf{encode['crf']:g}-{encode['preset']}"
    if encode["x264_params"]:
        tag += "-" + hashlib.sha1(repr(encode["x264_params"]).encode()).hexdigest()[:8]
    return tag


def _fingerprint(sources: Sequence[str]) -> list:
    """[basename, size in bytes, mtime in ns] of each source file: what identifies an encode's input."""
    out = []
    for s in sources:
        st = os.stat(s)
        out.append([os.path.basename(s), st.st_size, int(st.st_mtime_ns)])
    return out


def encode_cached(
    jobs: Sequence[tuple[str, Sequence[str], Callable[[], object]]],
    folder: str,
    settings: dict,
    *,
    progress: bool = True,
    desc: str = "encode",
    workers: int | None = None,
) -> list[str]:
    """Encode each camera's stream into ``folder`` once.

    Args:
        jobs: (camera name, source files whose size/mtime identify the input, frames factory: () -> iterable of
            uint8 [H,W,3]) per camera.
        folder: the cache folder of these settings; ``<name>.mp4`` and ``<name>.json`` (the fingerprint) go there.
        settings: the encoder settings (fps, gop, crf, preset, x264_params, and anything that changes the frames,
            e.g. a downsampling factor); a change of settings or sources re-encodes.
    Returns:
        the mp4 paths in ``jobs`` order.

    Several processes may fill one cache at once: every file is written under a temporary name of its own
    (``.<name>.<pid>.<random>.part.mp4`` / ``.tmp``) and renamed into place, so the last writer wins with a complete
    file; the temporaries of writers that were killed are removed here. A folder that cannot be written raises
    ``OSError`` saying it is the encode cache and how to move it.
    """
    from tqdm import tqdm  # deferred: the command line's startup imports io, tqdm only draws the bar

    from ..codec.encode import remove_stale_temporaries  # deferred: the startup imports io, not PyAV

    problem = _write_problem(folder)
    if problem is not None:
        raise OSError(
            f"{folder}: cannot write the encode cache (the low-delay H.264 re-encodes of the dataset's camera "
            f"streams): {problem}; pass cache_dir= to open_dataset or set CODGS_WARP_CACHE to a writable folder"
        )
    remove_stale_temporaries(folder)
    enc_kw = {k: settings[k] for k in ("fps", "gop", "crf", "preset", "x264_params") if k in settings}
    paths, todo = _stale_jobs(jobs, folder, settings)
    if not todo:
        return paths

    workers = workers or max(1, min(len(todo), os.cpu_count() or 1))
    with tqdm(total=len(todo), desc=desc, unit="camera", disable=not progress) as bar:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            for _ in ex.map(lambda item: _encode_job(item, enc_kw), todo):
                bar.update(1)
    return paths


def _stale_jobs(jobs, folder: str, settings: dict) -> tuple[list[str], list[tuple]]:
    """(the mp4 path of every job in ``folder``, in ``jobs`` order; the jobs to encode: (name, mp4, meta, the
    fingerprint wanted, frames factory) of those whose stream is missing or whose ``<name>.json`` records other
    settings or sources)."""
    paths, todo = [], []
    for name, sources, factory in jobs:
        mp4 = os.path.join(folder, f"{name}.mp4")
        meta = os.path.join(folder, f"{name}.json")
        want = {"settings": settings, "sources": _fingerprint(sources)}
        fresh = False
        if os.path.isfile(mp4) and os.path.isfile(meta):
            try:
                with open(meta) as f:
                    have = json.load(f)
                want_j = json.loads(json.dumps(want))
                fresh = have.get("settings") == want_j["settings"] and have.get("sources") == want_j["sources"]
            except (OSError, ValueError):
                fresh = False
        paths.append(mp4)
        if not fresh:
            todo.append((name, mp4, meta, want, factory))
    return paths, todo


def _encode_job(item: tuple, enc_kw: dict) -> str:
    """Encode one job of :func:`_stale_jobs` with the x264 settings ``enc_kw``, then write its fingerprint (with the
    stream's frames and size) under a temporary name renamed into place; returns the camera name."""
    from ..codec.encode import encode_video, temporary_file  # deferred: the startup imports io, not PyAV

    name, mp4, meta, want, factory = item
    summary = encode_video(factory(), mp4, **enc_kw)
    want = dict(want, frames=summary.frames, width=summary.width, height=summary.height)
    tmp = temporary_file(meta)
    try:
        with open(tmp, "w") as f:
            json.dump(want, f)
        os.replace(tmp, meta)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return name
