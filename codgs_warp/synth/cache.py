"""Synthetic datasets generated once and kept in the user cache: the demo scene of ``codgs-warp run --demo`` and
``codgs-warp view --demo``, the bench's scenes, and any preset / length / seed / encoder setting asked for.

A cached dataset is reused when its ``dataset.json`` records the settings asked for and it opens; otherwise it is
regenerated (with a warning when a damaged or stale one is replaced). Generation writes to a temporary sibling folder
renamed into place, so that an interrupted run leaves no half dataset under the final name.

It lives in :mod:`codgs_warp.synth` (it writes synthetic scenes), above :mod:`codgs_warp.io` (whose synthetic layout
reader opens what it writes): io never imports synth.
"""

from __future__ import annotations

import os
import shutil
import warnings

from ..codec.encode import process_alive
from ..io import open_dataset
from ..io.base import load_json, user_cache_dir
from .dataset import DATASET_FORMAT, preset_spec, write_dataset

__all__ = ["synthetic_dataset", "cached_dataset_ok", "demo_dataset", "DEMO_FRAMES", "DEMO_GOP", "DEMO_NAME"]

DEMO_FRAMES = 12
"""Frames of the demo scene."""
DEMO_GOP = 8
"""I-frame period of the demo scene."""
DEMO_NAME = "demo-tiny"
"""Folder of the demo scene in the cache."""


def synthetic_dataset(
    preset,
    *,
    frames: int,
    gop: int | None,
    seed: int = 0,
    device=None,
    root: str | None = None,
    name: str | None = None,
    progress: bool = True,
    **encoder,
) -> str:
    """Path of the cached synthetic dataset ``<root>/<name>``, generated once (``root`` default
    :func:`codgs_warp.io.user_cache_dir`, ``name`` default ``<preset>-f<frames>-g<gop>-s<seed>``). ``encoder``:
    ``x264_preset`` / ``x264_params`` / ``crf`` passed to the synthetic writer. ``preset``: a preset name, or a
    :class:`~codgs_warp.synth.SynthPreset` (a scene of the zoo), whose every field the cached dataset must then match.

    Generation writes to a temporary sibling folder ``<name>.partial<pid>`` renamed into place, so an interrupted
    run leaves no half dataset behind; the folders of killed runs (their process gone) are removed here.
    """
    # a SynthPreset: cached under its name, checked field by field
    spec = None if isinstance(preset, str) else preset_spec(preset)
    label = preset if spec is None else spec["name"]
    root = root or user_cache_dir()
    crf = encoder.get("crf")
    # a CRF other than the writer's default gives other videos: a cache entry of its own
    name = name or f"{label}-f{frames}-g{gop or 0}-s{seed}" + ("" if crf is None else f"-crf{float(crf):g}")
    path = os.path.join(root, name)
    x264_preset = encoder.get("x264_preset")
    if cached_dataset_ok(
        path, preset=label, frames=frames, gop=gop, seed=seed, x264_preset=x264_preset, spec=spec, crf=crf
    ):
        return path
    os.makedirs(root, exist_ok=True)
    _remove_stale_partials(root, name)
    _write_renamed(
        path,
        lambda tmp: write_dataset(
            tmp, preset=preset, frames=frames, gop=gop, seed=seed, device=device, progress=progress, **encoder
        ),
        lambda: cached_dataset_ok(
            path, preset=label, frames=frames, gop=gop, seed=seed, warn=False, x264_preset=x264_preset, spec=spec
        ),
    )
    return path


def _write_renamed(path: str, write, finished) -> None:
    """Run ``write(tmp)`` into the temporary sibling ``<path>.partial<pid>`` and rename it to ``path``, unless
    ``finished()`` says that another process completed ``path`` first (then the copy is dropped). On any error the
    copy is removed and the error raised, so that no half dataset is left under either name."""
    tmp = f"{path}.partial{os.getpid()}"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    try:
        write(tmp)
        if finished():  # another process finished first
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            if os.path.exists(path):
                shutil.rmtree(path)
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _remove_stale_partials(root: str, name: str) -> None:
    """Remove ``<root>/<name>.partial<pid>`` folders left by runs that were killed (no process with that pid)."""
    prefix = f"{name}.partial"
    for entry in os.listdir(root):
        if entry.startswith(prefix) and entry[len(prefix) :].isdigit():
            pid = int(entry[len(prefix) :])
            if pid != os.getpid() and not process_alive(pid):
                shutil.rmtree(os.path.join(root, entry), ignore_errors=True)


def cached_dataset_ok(
    path: str,
    *,
    preset: str,
    frames: int,
    gop,
    seed: int,
    warn: bool = True,
    x264_preset: str | None = None,
    spec: dict | None = None,
    crf: float | None = None,
) -> bool:
    """Whether ``path`` holds a complete dataset written with these settings and readable by ``open_dataset``
    (a stale or damaged cache entry is regenerated, with a warning). ``spec``: the ``synth_preset`` dict the dataset
    must have been written with (:func:`codgs_warp.synth.dataset.preset_spec`), or None to check the name only;
    ``x264_preset`` / ``crf``: the encoder settings it must have been written with (None: not checked)."""
    djson = os.path.join(path, "dataset.json")
    if not os.path.isfile(djson):
        return False
    try:
        info = load_json(djson)
        want = {"preset": preset, "frames": frames, "gop": gop, "seed": seed, "format": DATASET_FORMAT}
        if x264_preset is not None:
            want["x264_preset"] = x264_preset
        if crf is not None:
            want["crf"] = float(crf)
        if spec is not None:
            want["synth_preset"] = spec
        got = {k: info.get(k) for k in want}
        if got != want:
            raise ValueError(f"written with {got}, wanted {want}")
        open_dataset(path)
        return True
    except (OSError, ValueError) as e:
        if warn:
            warnings.warn(
                f"{path}: cached dataset not usable ({str(e).splitlines()[0] if str(e) else type(e).__name__}); "
                "regenerating it"
            )
        return False


def demo_dataset(device=None, *, root: str | None = None, progress: bool = True) -> str:
    """The demo: the tiny synthetic scene, :data:`DEMO_FRAMES` frames with an I-frame every :data:`DEMO_GOP`, cached as
    :data:`DEMO_NAME` under ``root`` (default the user cache)."""
    return synthetic_dataset(
        "tiny", frames=DEMO_FRAMES, gop=DEMO_GOP, seed=0, device=device, root=root, name=DEMO_NAME, progress=progress
    )
