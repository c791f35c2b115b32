"""Export a synthetic scene in the layouts users bring: a worked example of each, and real fixtures for the tests.

``codgs-warp synth OUT --layout colmap|panoptic|n3dv`` writes, besides the capture itself, the keyframe of frame 0
the way a trainer leaves it, in ``OUT/model`` (not where the layout would find it by itself, as in real life):

* ``colmap``: ``OUT/sparse/0/{cameras,images,points3D}.bin`` (or ``.txt``; one PINHOLE or SIMPLE_PINHOLE camera per
  image, image names ``camXX.png``, a sparse point cloud sampled from the scene with its tracks),
  ``OUT/videos/camXX.mp4`` (every camera) and ``OUT/model/`` an INRIA 3DGS output folder
  (``point_cloud/iteration_30000/point_cloud.ply``, ``cameras.json`` of the train cameras);
* ``panoptic``: ``OUT/{train,test}_meta.json``, ``OUT/ims/<cam>/%06d.jpg`` and ``OUT/model/params.npz`` (Dynamic 3D
  Gaussians' parameters of frame 0);
* ``n3dv``: ``OUT/poses_bounds.npy``, ``OUT/camXX.mp4`` and ``OUT/model/`` (INRIA).

With ``gop`` (an I-frame every ``gop`` frames) and more than one GOP, the keyframe of every I-frame is written too,
as ``OUT/gop_keyframes/%06d.ply`` named by frame (what a trainer run on each I-frame leaves), and the command streams
with them (``--keyframes OUT/gop_keyframes --gop G``). ``OUT/export.json`` records the settings and the command that
streams the export. The keyframe is the scene's
ground truth at frame 0 (a perfectly trained keyframe); the videos are the synthetic writer's low-delay streams.
The export is built in a temporary sibling folder and renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import numpy as np

from ..cameras import CameraRig
from ..gaussians import Gaussians
from ..io import open_dataset
from ..io.colmap import ColmapCamera, ColmapImage, ColmapModel, ColmapPoints, rotmat_to_qvec, write_model
from ..io.keyframes import write_inria_output
from ..io.n3dv import write_poses_bounds
from .dataset import write_dataset
from .scene import make_scene

__all__ = ["export_layout", "EXPORT_LAYOUTS"]

EXPORT_LAYOUTS = ("colmap", "panoptic", "n3dv")


def _cam_name(name: str) -> str:
    """The exported name ``camXX`` of the synthetic camera ``name`` ("0".."C-1")."""
    return f"cam{int(name):02d}"


def _colmap_model(rig, gaussians, *, camera_model: str, rng) -> ColmapModel:
    """The COLMAP model of ``rig`` (one ``camera_model`` camera per image) with a sparse cloud of up to 2000 of the
    keyframe's centres drawn by ``rng``, each with its track in the cameras that see it (unseen points left out)."""
    cams, ims = {}, {}
    means = gaussians.means_numpy().astype(np.float64)
    colors = np.clip(gaussians.colors_numpy(), 0, 1)
    sel = rng.choice(means.shape[0], size=min(2000, means.shape[0]), replace=False)
    P = means[sel]
    xys = {i: [] for i in range(rig.count)}
    tracks = [[] for _ in range(P.shape[0])]
    for c in range(rig.count):
        K, V = rig.Ks[c], rig.viewmats[c]
        if camera_model == "SIMPLE_PINHOLE":
            if abs(K[0, 0] - K[1, 1]) > 1e-9 * K[0, 0]:
                raise ValueError(
                    f"camera {rig.names[c]}: fx {K[0, 0]} != fy {K[1, 1]}; SIMPLE_PINHOLE needs one focal length (use "
                    "PINHOLE)"
                )
            params = (K[0, 0], K[0, 2], K[1, 2])
        elif camera_model == "PINHOLE":
            params = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        else:
            raise ValueError(f"the export writes PINHOLE or SIMPLE_PINHOLE cameras, not {camera_model}")
        cams[c + 1] = ColmapCamera(c + 1, camera_model, rig.width, rig.height, tuple(float(v) for v in params))
        pc = P @ V[:3, :3].T + V[:3, 3]
        ok = pc[:, 2] > 0.05
        uv = (pc[:, :2] / np.where(ok, pc[:, 2], 1.0)[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < rig.width) & (uv[:, 1] >= 0) & (uv[:, 1] < rig.height)
        for p in np.flatnonzero(ok):
            tracks[p].append((c + 1, len(xys[c])))
            xys[c].append((uv[p, 0], uv[p, 1], p + 1))
    for c in range(rig.count):
        a = np.asarray(xys[c], np.float64).reshape(-1, 3)
        ims[c + 1] = ColmapImage(
            c + 1,
            rotmat_to_qvec(rig.viewmats[c][:3, :3]),
            rig.viewmats[c][:3, 3].copy(),
            c + 1,
            f"{rig.names[c]}.png",
            a[:, :2],
            a[:, 2].astype(np.int64),
        )
    keep = [p for p in range(P.shape[0]) if tracks[p]]
    pts = ColmapPoints(
        np.asarray([p + 1 for p in keep], np.int64),
        P[keep],
        (colors[sel][keep] * 255 + 0.5).astype(np.uint8),
        np.full(len(keep), 0.5),
        [np.asarray(tracks[p], np.int32) for p in keep],
    )
    # renumber: only points with a track are written, keep the 2D points' references valid (unseen ones -> -1)
    valid = set(pts.ids.tolist())
    for c, im in ims.items():
        ids = np.asarray([i if i in valid else -1 for i in im.point3d_ids], np.int64)
        ims[c] = ColmapImage(im.image_id, im.qvec, im.tvec, im.camera_id, im.name, im.xys, ids)
    return ColmapModel(cams, ims, pts)


def _renamed(rig):
    """``rig`` with its cameras named ``camXX`` (the names the exported layouts use)."""
    return CameraRig(
        Ks=rig.Ks,
        viewmats=rig.viewmats,
        width=rig.width,
        height=rig.height,
        names=tuple(_cam_name(n) for n in rig.names),
    )


def _write_params(path: str, g) -> None:
    """Dynamic 3D Gaussians ``params.npz`` of one frame (time-independent [N, ...] arrays)."""
    np.savez(
        path,
        means3D=g.means_numpy(),
        unnorm_rotations=g.quats_numpy(),
        log_scales=g.log_scales.numpy().reshape(-1, 3),
        logit_opacities=g.opacity_logits.numpy().reshape(-1, 1),
        rgb_colors=g.colors_numpy(),
    )


def _check_out(out, *, layout: str, colmap_format: str, overwrite: bool) -> str:
    """The absolute export folder ``out`` once the arguments are known good: a known ``layout`` and COLMAP form, and a
    folder that is absent, empty, or (with ``overwrite``) an earlier export. Raises ``ValueError`` otherwise."""
    if layout not in EXPORT_LAYOUTS:
        raise ValueError(f"synth: unknown layout {layout!r}; choose from synthetic, {', '.join(EXPORT_LAYOUTS)}")
    if colmap_format not in ("bin", "txt"):
        raise ValueError(f"synth: --colmap-format must be bin or txt, got {colmap_format!r}")
    out = os.path.abspath(os.fspath(out))
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"{out}: exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out):
        if not os.path.isfile(os.path.join(out, "export.json")):
            raise ValueError(
                f"{out}: the folder is not empty and holds no export.json; refusing to write an export into it"
            )
        if not overwrite:
            raise ValueError(f"{out}: an export is already there (export.json); pass --overwrite to replace it")
    return out


def _export_colmap(src: str, dst: str, scene, g, *, camera_model: str, colmap_format: str, seed: int) -> None:
    """Write the COLMAP layout into ``dst``: the sparse model (cameras, images and a point cloud sampled from the
    keyframe ``g`` with its tracks), every camera's video as ``videos/camXX.mp4`` and the INRIA output folder ``model``
    of the train cameras; ``src``: the synthetic dataset written for it."""
    crig = _renamed(scene.rig)
    model = _colmap_model(crig, g, camera_model=camera_model, rng=np.random.default_rng(seed))
    write_model(os.path.join(dst, "sparse", "0"), model, text=colmap_format == "txt")
    os.makedirs(os.path.join(dst, "videos"))
    for n in scene.rig.names:
        shutil.copy2(os.path.join(src, "videos", f"{n}.mp4"), os.path.join(dst, "videos", f"{_cam_name(n)}.mp4"))
    write_inria_output(os.path.join(dst, "model"), g, _renamed(scene.train_rig))


def _export_n3dv(src: str, dst: str, scene, g, preset_name: str) -> None:
    """Write the Neural 3D Video layout into ``dst``: ``poses_bounds.npy`` (LLFF poses and each camera's depth bounds,
    the 1st and 99th percentile of the keyframe's depths with a margin), ``camXX.mp4`` and the INRIA output folder
    ``model``. Raises ``ValueError`` for a rig that LLFF poses cannot describe."""
    crig = _renamed(scene.rig)
    means = g.means_numpy().astype(np.float64)
    bounds = []
    for c in range(crig.count):
        z = (means @ crig.viewmats[c][:3, :3].T + crig.viewmats[c][:3, 3])[:, 2]
        z = z[z > 0.05]
        bounds.append([max(0.05, float(np.percentile(z, 1)) * 0.9), float(np.percentile(z, 99)) * 1.1])
    try:
        write_poses_bounds(os.path.join(dst, "poses_bounds.npy"), crig, np.asarray(bounds))
    except ValueError as e:
        raise ValueError(
            f"synth --layout n3dv: preset '{preset_name}' cannot be written as LLFF poses ({e}); use the "
            "tiny or n3dv-like preset"
        ) from None
    for n in scene.rig.names:
        shutil.copy2(os.path.join(src, "videos", f"{n}.mp4"), os.path.join(dst, f"{_cam_name(n)}.mp4"))
    write_inria_output(os.path.join(dst, "model"), g, _renamed(scene.train_rig))


def _export_panoptic(src: str, dst: str, g) -> None:
    """Write the PanopticSports layout into ``dst``: the dataset's meta files and JPEG frames as they are, and the
    keyframe ``g`` as Dynamic 3D Gaussians' ``model/params.npz``."""
    for f in ("train_meta.json", "test_meta.json"):
        shutil.copy2(os.path.join(src, f), os.path.join(dst, f))
    shutil.copytree(os.path.join(src, "ims"), os.path.join(dst, "ims"))
    os.makedirs(os.path.join(dst, "model"))
    _write_params(os.path.join(dst, "model", "params.npz"), g)


def _copy_gop_keyframes(src: str, dst: str) -> list[int]:
    """The I-frames of the dataset ``src`` (sorted frame indices of its keyframes); with more than one, a keyframe per
    GOP is copied to ``dst/gop_keyframes/%06d.ply`` by frame, as a trainer run on each I-frame leaves them."""
    i_frames = sorted(
        int(os.path.splitext(f)[0]) for f in os.listdir(os.path.join(src, "keyframes")) if f.endswith(".ply")
    )
    if len(i_frames) > 1:
        os.makedirs(os.path.join(dst, "gop_keyframes"))
        for t in i_frames:
            shutil.copy2(
                os.path.join(src, "keyframes", f"{t:06d}.ply"), os.path.join(dst, "gop_keyframes", f"{t:06d}.ply")
            )
    return i_frames


def _run_command(out: str, kf: str, *, layout: str, i_frames: list[int], gop, test_names: list[str]) -> str:
    """The ``codgs-warp run`` line that streams the export ``out`` with the keyframe source ``kf``."""
    cmd = f"codgs-warp run {out} --keyframes {kf}"
    if len(i_frames) > 1:
        cmd += f" --gop {int(gop)}"
    if layout == "colmap":
        cmd += f" --test-cameras {','.join(test_names)}"
    elif layout == "n3dv":
        cmd += f" --test-cameras {','.join(test_names)} --downsample 1"
    return cmd


def _camera_names(scene, layout: str) -> tuple[list[str], list[str]]:
    """(test, train) camera names of ``scene``'s export in ``layout``: ``camXX`` but in the panoptic layout, which
    keeps the synthetic names; no train list without held-out cameras."""
    names = list(scene.rig.names)  # every camera, in name order "0".."C-1"
    test = [names[i] for i in scene.test_indices]
    test_names = test if layout == "panoptic" else [_cam_name(n) for n in test]
    train_names = [
        n
        for n in (test_names and ([_cam_name(x) for x in names] if layout != "panoptic" else names))
        if n not in test_names
    ]
    return test_names, train_names


def _write_export(
    src: str, dst: str, out: str, layout: str, frames: int, gop, seed: int, colmap_format: str, camera_model: str
) -> dict:
    """Write the export of the synthetic dataset ``src`` into ``dst`` (renamed to ``out`` by the caller): the layout,
    the scene's keyframe as the layout's trainer leaves it and the GOP keyframes. Returns the ``export.json`` dict."""
    info = open_dataset(src).info
    os.makedirs(dst)
    g = Gaussians.load_ply(os.path.join(src, "keyframes", "000000.ply"), device="cpu")
    scene = make_scene(info["preset"], seed=seed)
    if layout == "colmap":
        _export_colmap(src, dst, scene, g, camera_model=camera_model, colmap_format=colmap_format, seed=seed)
    elif layout == "n3dv":
        _export_n3dv(src, dst, scene, g, info["preset"])
    else:  # panoptic
        _export_panoptic(src, dst, g)
    test_names, train_names = _camera_names(scene, layout)
    kf = os.path.join(out, "model", "params.npz") if layout == "panoptic" else os.path.join(out, "model")
    i_frames = _copy_gop_keyframes(src, dst)
    if len(i_frames) > 1:
        kf = os.path.join(out, "gop_keyframes")
    return {
        "layout": layout,
        "preset": info["preset"],
        "frames": int(frames),
        "gop": gop,
        "seed": int(seed),
        "colmap_format": colmap_format if layout == "colmap" else None,
        "camera_model": camera_model if layout == "colmap" else None,
        "keyframes": kf,
        "i_frames": i_frames,
        "test_cameras": test_names,
        "train_cameras": train_names,
        "command": _run_command(out, kf, layout=layout, i_frames=i_frames, gop=gop, test_names=test_names),
    }


def export_layout(
    out,
    *,
    layout: str,
    preset="tiny",
    frames: int,
    gop: int | None = None,
    seed: int = 0,
    device=None,
    crf: float = 20,
    x264_preset: str = "veryfast",
    noise: float = 1.0,
    colmap_format: str = "bin",
    camera_model: str = "PINHOLE",
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Write the synthetic scene ``preset`` into ``out`` in ``layout`` (see the module docstring).

    Args:
        layout: "colmap" | "panoptic" | "n3dv".
        frames, gop, seed, device, crf, x264_preset, noise: as :func:`codgs_warp.synth.write_dataset`.
        colmap_format: "bin" or "txt" (the COLMAP model's form); camera_model: "PINHOLE" or "SIMPLE_PINHOLE".
        overwrite: replace an earlier export in ``out`` (a folder with ``export.json``); any other non-empty
            folder is refused.
    Returns:
        the ``export.json`` dict: ``layout``, ``preset``, ``frames``, ``gop``, ``seed``, ``keyframes`` (path of the
        keyframe source), ``test_cameras``, ``train_cameras``, ``command`` (the ``codgs-warp run`` line).
    """
    out = _check_out(out, layout=layout, colmap_format=colmap_format, overwrite=overwrite)
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    work = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.export-", dir=parent)
    try:
        src = os.path.join(work, "synthetic")
        write_dataset(
            src,
            preset=preset,
            frames=frames,
            gop=gop,
            seed=seed,
            device=device,
            crf=crf,
            x264_preset=x264_preset,
            images=layout == "panoptic",
            noise=noise,
            progress=progress,
        )
        dst = os.path.join(work, "export")
        summary = _write_export(src, dst, out, layout, frames, gop, seed, colmap_format, camera_model)
        with open(os.path.join(dst, "export.json"), "w") as f:
            json.dump(summary, f, indent=1)
        if os.path.isdir(out):
            shutil.rmtree(out)
        os.replace(dst, out)
        return summary
    finally:
        shutil.rmtree(work, ignore_errors=True)
