"""COLMAP sparse models: a reader and writer of the documented binary and text formats.

A model is the folder ``sparse/0`` that COLMAP's mapper writes, holding ``cameras``, ``images`` and ``points3D``,
each as ``.bin`` (little-endian binary) or ``.txt``:

=================  ==========================================================================================
file               per record
=================  ==========================================================================================
cameras            camera_id, model, width, height, params (how many and which: :data:`CAMERA_MODELS`)
images             image_id, qvec (w, x, y, z), tvec, camera_id, name; then its 2D points (x, y, point3D_id)
points3D           point3D_id, xyz, rgb (uint8), reprojection error, track of (image_id, point2D_idx)
=================  ==========================================================================================

Binary records: cameras ``uint64 count``, then ``int32 camera_id, int32 model_id, uint64 width, uint64 height,
float64 params[n]``; images ``uint64 count``, then ``int32 image_id, float64 qvec[4], float64 tvec[3], int32
camera_id, name (bytes up to a NUL), uint64 num_points2D, (float64 x, float64 y, int64 point3D_id)[num_points2D]``;
points3D ``uint64 count``, then ``uint64 point3D_id, float64 xyz[3], uint8 rgb[3], float64 error, uint64
track_length, (int32 image_id, int32 point2D_idx)[track_length]``. Text files hold the same fields, one record
per line (an image takes two lines: its pose, then its 2D points), ``#`` starts a comment line. Newer COLMAP
versions also write ``rigs`` and ``frames`` files; they describe rigs of sensors and are not read here.

Conventions (the same as :mod:`codgs_warp.cameras`): ``qvec, tvec`` map world to camera (``x_cam = R(q) x_world
+ t``) with OpenCV axes (x right, y down, z forward); pixel centres sit at half-integers (the top-left pixel's
centre is (0.5, 0.5)). Units are the model's own (COLMAP's scale is arbitrary unless the model was scaled).

Camera models. Every model COLMAP defines is read (its parameter count is needed to parse the binary file).
Which ones a stream can use (:meth:`ColmapCamera.pinhole`): SIMPLE_PINHOLE, PINHOLE as they are; SIMPLE_RADIAL,
RADIAL, OPENCV and FULL_OPENCV through OpenCV's distortion coefficients (:meth:`ColmapCamera.opencv_distortion`),
with which the frames are undistorted once to the pinhole camera of the same fx, fy, cx, cy
(:func:`undistort_maps`); the fisheye, FOV, thin-prism, division and equirectangular models are refused with
the reason (their projection is not a pinhole plus OpenCV's radial-tangential terms).
"""

from __future__ import annotations

import os
import struct
import tempfile
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = [
    "CAMERA_MODELS",
    "UNDISTORTABLE_MODELS",
    "ColmapCamera",
    "ColmapImage",
    "ColmapPoints",
    "ColmapModel",
    "read_model",
    "write_model",
    "find_model",
    "qvec_to_rotmat",
    "rotmat_to_qvec",
    "undistort_maps",
]

CAMERA_MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "FOV": (7, ("fx", "fy", "cx", "cy", "omega")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    "RAD_TAN_THIN_PRISM_FISHEYE": (
        11,
        ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1", "s0", "s1", "s2", "s3"),
    ),
    "SIMPLE_DIVISION": (12, ("f", "cx", "cy", "k")),
    "DIVISION": (13, ("fx", "fy", "cx", "cy", "k")),
    "SIMPLE_FISHEYE": (14, ("f", "cx", "cy")),
    "FISHEYE": (15, ("fx", "fy", "cx", "cy")),
    "EUCM": (16, ("fx", "fy", "cx", "cy", "alpha", "beta")),
    "EQUIRECTANGULAR": (17, ("w", "h")),
}
"""COLMAP camera model name -> (model id in the binary files, parameter names in file order)."""

_MODEL_BY_ID = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORTABLE_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
"""Models with distortion that a capture undistorts once (OpenCV's radial-tangential / rational model)."""


# ---------------------------------------------------------------------------------------------------------
# rotations


def qvec_to_rotmat(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z) [4] -> rotation matrix [3,3] (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_qvec(R) -> np.ndarray:
    """Rotation matrix [3,3] -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method, stable for every angle)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    i = int(np.argmax(cands))
    if i == 0:
        s = 2.0 * np.sqrt(max(1.0 + tr, 1e-300))
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 1e-300))
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 1e-300))
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 1e-300))
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# ---------------------------------------------------------------------------------------------------------
# records


@dataclass(frozen=True)
class ColmapCamera:
    """One COLMAP camera: ``model`` a key of :data:`CAMERA_MODELS`, ``params`` in that model's order (pixels)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def param(self, name: str) -> float:
        return float(self.params[CAMERA_MODELS[self.model][1].index(name)])

    @property
    def K(self) -> np.ndarray:
        """[3,3] the pinhole part of the model (fx, fy, cx, cy; f for both where the model has one focal length).

        Raises ``ValueError`` for models without a pinhole part (equirectangular)."""
        names = CAMERA_MODELS[self.model][1]
        if "cx" not in names:
            raise ValueError(f"camera {self.camera_id}: model {self.model} has no focal length / principal point")
        fx = self.param("f") if "f" in names else self.param("fx")
        fy = self.param("f") if "f" in names else self.param("fy")
        return np.array([[fx, 0.0, self.param("cx")], [0.0, fy, self.param("cy")], [0.0, 0.0, 1.0]])

    def opencv_distortion(self) -> np.ndarray | None:
        """OpenCV distortion coefficients (k1, k2, p1, p2[, k3, k4, k5, k6]) of the model, None where it has none
        (pinhole models, or a distortion model whose coefficients are all 0).

        Raises ``ValueError`` naming the reason for models that OpenCV's radial-tangential model does not express.
        """
        m = self.model
        if m in PINHOLE_MODELS:
            return None
        p = dict(zip(CAMERA_MODELS[m][1], self.params))
        if m == "SIMPLE_RADIAL":
            d = [p["k"], 0.0, 0.0, 0.0]
        elif m == "RADIAL":
            d = [p["k1"], p["k2"], 0.0, 0.0]
        elif m == "OPENCV":
            d = [p["k1"], p["k2"], p["p1"], p["p2"]]
        elif m == "FULL_OPENCV":  # COLMAP's FULL_OPENCV is OpenCV's rational model (k1, k2, p1, p2, k3, k4, k5, k6)
            d = [p["k1"], p["k2"], p["p1"], p["p2"], p["k3"], p["k4"], p["k5"], p["k6"]]
        else:
            raise ValueError(
                f"camera {self.camera_id}: COLMAP model {m} is not supported: its projection is not a pinhole with "
                f"OpenCV's radial-tangential distortion ({', '.join(PINHOLE_MODELS + UNDISTORTABLE_MODELS)} are); "
                "undistort the images with COLMAP (image_undistorter) and give its PINHOLE model, with videos of the "
                "undistorted frames"
            )
        d = np.asarray(d, dtype=np.float64)
        return None if not np.any(d) else d


@dataclass(frozen=True)
class ColmapImage:
    """One registered image: world->camera pose ``qvec`` (w, x, y, z) and ``tvec``, its camera, its file name, and
    its 2D points ``xys`` float64 [M,2] (pixels) with ``point3d_ids`` int64 [M] (-1 where none)."""

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def viewmat(self) -> np.ndarray:
        """[4,4] world->camera (OpenCV axes)."""
        V = np.eye(4)
        V[:3, :3] = qvec_to_rotmat(self.qvec)
        V[:3, 3] = self.tvec
        return V


@dataclass
class ColmapPoints:
    """The sparse points: ``ids`` int64 [P], ``xyz`` float64 [P,3], ``rgb`` uint8 [P,3], ``error`` float64 [P] (px),
    ``tracks`` list of P int32 [L,2] arrays of (image_id, point2D_idx)."""

    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tracks: list = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass
class ColmapModel:
    """A COLMAP sparse model: ``cameras`` {camera_id: ColmapCamera}, ``images`` {image_id: ColmapImage},
    ``points`` :class:`ColmapPoints`; ``path`` the folder and ``format`` ".bin" | ".txt" it was read from."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: ColmapPoints = field(default_factory=ColmapPoints)
    path: str = ""
    format: str = ""


# ---------------------------------------------------------------------------------------------------------
# reading


class _Reader:
    """Little-endian reads from a bytes buffer with a clear error at a truncation."""

    def __init__(self, data: bytes, path: str):
        self.data, self.pos, self.path = data, 0, path

    def take(self, fmt: str, what: str):
        n = struct.calcsize("<" + fmt)
        if self.pos + n > len(self.data):
            raise ValueError(f"{self.path}: truncated at byte {self.pos} while reading {what}")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += n
        return out

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dt = np.dtype(dtype)
        n = dt.itemsize * count
        if count < 0 or self.pos + n > len(self.data):
            raise ValueError(f"{self.path}: truncated at byte {self.pos} while reading {what}")
        a = np.frombuffer(self.data, dtype=dt, count=count, offset=self.pos)
        self.pos += n
        return a

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise ValueError(f"{self.path}: truncated at byte {self.pos} while reading {what} (no NUL ending the name)")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"{self.path}: {what} is not UTF-8 text") from None

    def done(self) -> None:
        if self.pos != len(self.data):
            raise ValueError(
                f"{self.path}: {len(self.data) - self.pos} bytes after the last record (not a COLMAP file, or a "
                "different version)"
            )


def _read_bytes(path: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise OSError(f"{path}: cannot read ({e.strerror or e})") from None


def _make_camera(cid: int, model: str, width: int, height: int, params, path: str, where: str) -> ColmapCamera:
    n = len(CAMERA_MODELS[model][1])
    if len(params) != n:
        raise ValueError(
            f"{path}: {where}: model {model} takes {n} parameters ({', '.join(CAMERA_MODELS[model][1])}), got "
            f"{len(params)}"
        )
    if width <= 0 or height <= 0:
        raise ValueError(f"{path}: {where}: image size {width}x{height} is not positive")
    params = tuple(float(p) for p in params)
    if not all(np.isfinite(params)):
        raise ValueError(f"{path}: {where}: parameters hold NaN or Inf: {params}")
    return ColmapCamera(int(cid), model, int(width), int(height), params)


def _read_cameras_bin(path: str) -> dict[int, ColmapCamera]:
    r = _Reader(_read_bytes(path), path)
    (n,) = r.take("Q", "the camera count")
    out = {}
    for i in range(n):
        cid, mid, w, h = r.take("iiQQ", f"camera record {i}")
        if mid not in _MODEL_BY_ID:
            raise ValueError(f"{path}: camera {cid}: unknown camera model id {mid} (known: 0..{max(_MODEL_BY_ID)})")
        model = _MODEL_BY_ID[mid]
        params = r.array("<f8", len(CAMERA_MODELS[model][1]), f"the parameters of camera {cid}")
        out[cid] = _make_camera(cid, model, w, h, params, path, f"camera {cid}")
    r.done()
    return out


def _text_lines(path: str):
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text (a binary model named .txt?)") from None
    except OSError as e:
        raise OSError(f"{path}: cannot read ({e.strerror or e})") from None
    for no, line in enumerate(lines, 1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield no, s


def _numbers(tokens, conv, path, no, what):
    try:
        return [conv(t) for t in tokens]
    except ValueError:
        raise ValueError(f"{path}: line {no}: {what} is not numeric: {' '.join(tokens)[:80]}") from None


def _read_cameras_txt(path: str) -> dict[int, ColmapCamera]:
    out = {}
    for no, s in _text_lines(path):
        tok = s.split()
        if len(tok) < 4:
            raise ValueError(f"{path}: line {no}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {s[:80]!r}")
        cid, w, h = _numbers([tok[0], tok[2], tok[3]], int, path, no, "CAMERA_ID / WIDTH / HEIGHT")
        model = tok[1]
        if model not in CAMERA_MODELS:
            raise ValueError(f"{path}: line {no}: unknown camera model {model!r} (known: {', '.join(CAMERA_MODELS)})")
        params = _numbers(tok[4:], float, path, no, "the parameters")
        if cid in out:
            raise ValueError(f"{path}: line {no}: camera id {cid} repeated")
        out[cid] = _make_camera(cid, model, w, h, params, path, f"line {no}")
    return out


def _read_images_bin(path: str) -> dict[int, ColmapImage]:
    r = _Reader(_read_bytes(path), path)
    (n,) = r.take("Q", "the image count")
    pt = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    out = {}
    for i in range(n):
        vals = r.take("i4d3di", f"image record {i}")
        iid, q, t, cid = vals[0], np.array(vals[1:5]), np.array(vals[5:8]), vals[8]
        name = r.cstring(f"the name of image {iid}")
        (m,) = r.take("Q", f"the 2D point count of image {iid}")
        pts = r.array(pt, m, f"the 2D points of image {iid} ({name})")
        out[iid] = _make_image(
            iid,
            q,
            t,
            cid,
            name,
            np.stack([pts["x"], pts["y"]], -1) if m else np.zeros((0, 2)),
            pts["id"].astype(np.int64),
            path,
            f"image {iid} ({name})",
        )
    r.done()
    return out


def _make_image(iid, q, t, cid, name, xys, ids, path, where) -> ColmapImage:
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise ValueError(f"{path}: {where}: pose holds NaN or Inf")
    nq = np.linalg.norm(q)
    if abs(nq - 1.0) > 1e-3:
        raise ValueError(f"{path}: {where}: quaternion (QW, QX, QY, QZ) = {q.tolist()} is not unit (norm {nq:.6g})")
    if not name:
        raise ValueError(f"{path}: {where}: empty image name")
    return ColmapImage(
        int(iid),
        q if abs(nq - 1.0) < 1e-12 else q / nq,
        t,
        int(cid),
        name,
        np.asarray(xys, dtype=np.float64).reshape(-1, 2),
        np.asarray(ids, dtype=np.int64),
    )


def _looks_like_pose(tokens) -> bool:
    """A pose line has IMAGE_ID, 7 pose numbers, CAMERA_ID and a name; a 2D-points line only numbers."""
    if len(tokens) < 10:
        return False
    try:
        float(tokens[9])
    except ValueError:
        return True
    return len(tokens) % 3 != 0


def _read_images_txt(path: str) -> dict[int, ColmapImage]:
    try:
        with open(path, encoding="utf-8") as f:
            raw = f.read().splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text (a binary model named .txt?)") from None
    except OSError as e:
        raise OSError(f"{path}: cannot read ({e.strerror or e})") from None
    # every non-comment line, empty ones included: an image without 2D points has an empty second line
    lines = [(no, line.strip()) for no, line in enumerate(raw, 1) if not line.strip().startswith("#")]
    out = {}
    i = 0
    while i < len(lines):
        no, s = lines[i]
        i += 1
        if not s:
            continue
        tok = s.split()
        if len(tok) < 10:
            raise ValueError(
                f"{path}: line {no}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {s[:80]!r}"
            )
        iid, cid = _numbers([tok[0], tok[8]], int, path, no, "IMAGE_ID / CAMERA_ID")
        qt = _numbers(tok[1:8], float, path, no, "the pose")
        name = " ".join(tok[9:])
        ptok: list[str] = []
        pno = no + 1
        if i < len(lines) and not _looks_like_pose(lines[i][1].split()):
            pno, pts_line = lines[i]
            ptok = pts_line.split()
            i += 1
        if len(ptok) % 3:
            raise ValueError(f"{path}: line {pno}: the 2D points of image {iid} are not (X, Y, POINT3D_ID) triples")
        a = np.asarray(_numbers(ptok, float, path, pno, "the 2D points"), dtype=np.float64).reshape(-1, 3)
        if iid in out:
            raise ValueError(f"{path}: line {no}: image id {iid} repeated")
        out[iid] = _make_image(
            iid, qt[:4], qt[4:], cid, name, a[:, :2], a[:, 2].astype(np.int64), path, f"line {no} (image {name})"
        )
    return out


def _read_points_bin(path: str) -> ColmapPoints:
    r = _Reader(_read_bytes(path), path)
    (n,) = r.take("Q", "the point count")
    ids = np.zeros(n, np.int64)
    xyz = np.zeros((n, 3))
    rgb = np.zeros((n, 3), np.uint8)
    err = np.zeros(n)
    tracks = []
    for i in range(n):
        v = r.take("Q3d3BdQ", f"point record {i}")
        ids[i], xyz[i], rgb[i], err[i] = v[0], v[1:4], v[4:7], v[7]
        tracks.append(r.array("<i4", 2 * v[8], f"the track of point {v[0]}").reshape(-1, 2).astype(np.int32))
    r.done()
    return ColmapPoints(ids, xyz, rgb, err, tracks)


def _read_points_txt(path: str) -> ColmapPoints:
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    for no, s in _text_lines(path):
        tok = s.split()
        if len(tok) < 8 or (len(tok) - 8) % 2:
            raise ValueError(
                f"{path}: line {no}: expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)..., got {s[:80]!r}"
            )
        ids.append(_numbers(tok[:1], int, path, no, "POINT3D_ID")[0])
        xyz.append(_numbers(tok[1:4], float, path, no, "X Y Z"))
        c = _numbers(tok[4:7], int, path, no, "R G B")
        if not all(0 <= v <= 255 for v in c):
            raise ValueError(f"{path}: line {no}: colour {c} outside 0..255")
        rgb.append(c)
        err.append(_numbers(tok[7:8], float, path, no, "ERROR")[0])
        tracks.append(np.asarray(_numbers(tok[8:], int, path, no, "the track"), np.int32).reshape(-1, 2))
    return ColmapPoints(
        np.asarray(ids, np.int64),
        np.asarray(xyz, np.float64).reshape(-1, 3),
        np.asarray(rgb, np.uint8).reshape(-1, 3),
        np.asarray(err, np.float64),
        tracks,
    )


_FILES = ("cameras", "images", "points3D")


def find_model(folder) -> str:
    """The model folder under ``folder``: ``folder`` itself when it holds ``cameras.bin|txt``, else ``folder/sparse/0``
    or ``folder/sparse``; ``OSError`` naming what was looked for otherwise."""
    p = os.fspath(folder)
    for cand in (p, os.path.join(p, "sparse", "0"), os.path.join(p, "sparse")):
        if any(os.path.isfile(os.path.join(cand, f"cameras{ext}")) for ext in (".bin", ".txt")):
            return cand
    raise OSError(
        f"{p}: no COLMAP model (cameras.bin or cameras.txt in {p}, {os.path.join(p, 'sparse', '0')} or "
        f"{os.path.join(p, 'sparse')})"
    )


def read_model(folder, *, points: bool = True) -> ColmapModel:
    """Read the COLMAP model in ``folder`` (or its ``sparse/0``, see :func:`find_model`).

    The binary form is read when ``cameras.bin`` is there, else the text form; ``cameras`` and ``images`` of the
    same form are required, ``points3D`` is optional (read only with ``points=True``). Raises ``OSError`` for a
    missing file and ``ValueError`` naming the file and the record for malformed content (truncation, an unknown
    camera model, a wrong parameter count, a non-unit quaternion, an image whose camera is not in the model).
    """
    d = find_model(folder)
    ext = ".bin" if os.path.isfile(os.path.join(d, "cameras.bin")) else ".txt"
    paths = {f: os.path.join(d, f + ext) for f in _FILES}
    if not os.path.isfile(paths["images"]):
        raise OSError(
            f"{paths['images']}: not found (the model in {d} has {os.path.basename(paths['cameras'])} but no "
            f"images{ext})"
        )
    binary = ext == ".bin"
    cameras = (_read_cameras_bin if binary else _read_cameras_txt)(paths["cameras"])
    images = (_read_images_bin if binary else _read_images_txt)(paths["images"])
    for im in images.values():
        if im.camera_id not in cameras:
            raise ValueError(
                f"{paths['images']}: image {im.image_id} ({im.name}) refers to camera {im.camera_id}, which "
                f"{paths['cameras']} does not define"
            )
    pts = ColmapPoints()
    if points and os.path.isfile(paths["points3D"]):
        pts = (_read_points_bin if binary else _read_points_txt)(paths["points3D"])
    return ColmapModel(cameras=cameras, images=images, points=pts, path=d, format=ext)


# ---------------------------------------------------------------------------------------------------------
# writing


def _atomic_write(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary sibling renamed into place."""
    fd, tmp = tempfile.mkstemp(
        prefix="." + os.path.basename(path) + ".", suffix=".part", dir=os.path.dirname(os.path.abspath(path))
    )
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_model(folder, model: ColmapModel, *, text: bool = False) -> str:
    """Write ``model`` into ``folder`` (created) as ``cameras``, ``images`` and ``points3D`` ``.bin`` (default) or
    ``.txt`` (``text=True``); each file is written to a temporary name and renamed. Returns the folder."""
    d = os.fspath(folder)
    os.makedirs(d, exist_ok=True)
    cams = [model.cameras[k] for k in sorted(model.cameras)]
    ims = [model.images[k] for k in sorted(model.images)]
    P = model.points
    for c in cams:
        if c.model not in CAMERA_MODELS or len(c.params) != len(CAMERA_MODELS[c.model][1]):
            raise ValueError(
                f"{d}: camera {c.camera_id}: model {c.model} with {len(c.params)} parameters is not a COLMAP camera"
            )
    if text:
        _atomic_write(os.path.join(d, "cameras.txt"), _cameras_txt(cams))
        _atomic_write(os.path.join(d, "images.txt"), _images_txt(ims))
        _atomic_write(os.path.join(d, "points3D.txt"), _points_txt(P))
        return d
    _atomic_write(os.path.join(d, "cameras.bin"), _cameras_bin(cams))
    _atomic_write(os.path.join(d, "images.bin"), _images_bin(ims))
    _atomic_write(os.path.join(d, "points3D.bin"), _points_bin(P))
    return d


def _cameras_txt(cams: list[ColmapCamera]) -> bytes:
    """COLMAP's ``cameras.txt`` of ``cams`` (parameters as Python's shortest round-trip floats)."""
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(cams)}",
    ]
    lines += [
        f"{c.camera_id} {c.model} {c.width} {c.height} " + " ".join(repr(float(p)) for p in c.params) for c in cams
    ]
    return ("\n".join(lines) + "\n").encode()


def _images_txt(ims: list[ColmapImage]) -> bytes:
    """COLMAP's ``images.txt`` of ``ims``: per image its pose line and its 2D points line."""
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(ims)}",
    ]
    for im in ims:
        lines.append(
            f"{im.image_id} " + " ".join(repr(float(v)) for v in (*im.qvec, *im.tvec)) + f" {im.camera_id} {im.name}"
        )
        lines.append(" ".join(f"{x!r} {y!r} {int(i)}" for (x, y), i in zip(im.xys.tolist(), im.point3d_ids)))
    return ("\n".join(lines) + "\n").encode()


def _points_txt(P: ColmapPoints) -> bytes:
    """COLMAP's ``points3D.txt`` of ``P``: per point its id, position, colour, error and track."""
    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(P)}",
    ]
    for i in range(len(P)):
        tr = " ".join(str(int(v)) for v in np.asarray(P.tracks[i]).reshape(-1))
        lines.append(
            f"{int(P.ids[i])} "
            + " ".join(repr(float(v)) for v in P.xyz[i])
            + " "
            + " ".join(str(int(v)) for v in P.rgb[i])
            + f" {float(P.error[i])!r}"
            + (f" {tr}" if tr else "")
        )
    return ("\n".join(lines) + "\n").encode()


def _cameras_bin(cams: list[ColmapCamera]) -> bytes:
    """COLMAP's ``cameras.bin`` of ``cams`` (little-endian)."""
    buf = [struct.pack("<Q", len(cams))]
    for c in cams:
        buf.append(struct.pack("<iiQQ", c.camera_id, CAMERA_MODELS[c.model][0], c.width, c.height))
        buf.append(np.asarray(c.params, "<f8").tobytes())
    return b"".join(buf)


def _images_bin(ims: list[ColmapImage]) -> bytes:
    """COLMAP's ``images.bin`` of ``ims`` (little-endian; names NUL-terminated UTF-8)."""
    buf = [struct.pack("<Q", len(ims))]
    pt = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    for im in ims:
        buf.append(struct.pack("<i4d3di", im.image_id, *im.qvec, *im.tvec, im.camera_id))
        buf.append(im.name.encode("utf-8") + b"\x00")
        a = np.zeros(im.xys.shape[0], pt)
        a["x"], a["y"], a["id"] = im.xys[:, 0], im.xys[:, 1], im.point3d_ids
        buf.append(struct.pack("<Q", a.shape[0]) + a.tobytes())
    return b"".join(buf)


def _points_bin(P: ColmapPoints) -> bytes:
    """COLMAP's ``points3D.bin`` of ``P`` (little-endian)."""
    buf = [struct.pack("<Q", len(P))]
    for i in range(len(P)):
        tr = np.asarray(P.tracks[i], "<i4").reshape(-1, 2)
        buf.append(
            struct.pack(
                "<Q3d3BdQ", int(P.ids[i]), *P.xyz[i], *(int(v) for v in P.rgb[i]), float(P.error[i]), tr.shape[0]
            )
        )
        buf.append(tr.tobytes())
    return b"".join(buf)


# ---------------------------------------------------------------------------------------------------------
# undistortion


def undistort_maps(
    K: np.ndarray, distortion: np.ndarray, width: int, height: int, *, K_new: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (float32 [height, width] x and y) that undistort an image of the camera (``K``, OpenCV
    ``distortion``) to the pinhole camera ``K_new`` (default ``K``) of ``width`` x ``height``.

    COLMAP puts pixel centres at half-integers and OpenCV at integers: both principal points are shifted by -0.5
    for OpenCV and the maps are in OpenCV's pixel indices, so that pixel (i, j) of the output is the pinhole
    image at continuous coordinate (j + 0.5, i + 0.5) of :mod:`codgs_warp.cameras`.
    """
    Ks = np.asarray(K, dtype=np.float64).copy()
    Kd = Ks.copy() if K_new is None else np.asarray(K_new, dtype=np.float64).copy()
    for M in (Ks, Kd):
        M[0, 2] -= 0.5
        M[1, 2] -= 0.5
    return cv2.initUndistortRectifyMap(
        Ks, np.asarray(distortion, np.float64), None, Kd, (int(width), int(height)), cv2.CV_32FC1
    )
