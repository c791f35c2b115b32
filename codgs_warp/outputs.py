"""The files of a run: JSON written atomically with NaN/Inf as null, the per-frame CSV of a ``metrics.json`` dict,
and H.264 videos of a rendering beside its reference under a caption strip.

Every file is written to a temporary name beside its path and renamed into place, so that an interrupted writer
never leaves a half file under the final name.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os

import av
import cv2
import numpy as np

from .results import METRIC_SERIES, json_ready

__all__ = ["atomic_write_text", "write_json", "write_frames_csv", "caption_strip", "SideBySideVideo"]


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file renamed into place."""
    path = os.fspath(path)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
    os.replace(tmp, path)


def write_json(obj, path, *, compact: bool = False) -> None:
    """Write ``obj`` as JSON atomically, indented (``compact``: on one line, no spaces, for results that are committed
    and large); NaN/Inf become null (:func:`codgs_warp.results.json_ready`)."""
    text = json.dumps(json_ready(obj), separators=(",", ":")) if compact else json.dumps(json_ready(obj), indent=1)
    atomic_write_text(path, text + "\n")


def write_frames_csv(metrics: dict, path) -> None:
    """One row per (frame, method) of a ``metrics.json`` dict: frame, kind, method, metrics, ms per stage, skipped."""
    methods = metrics["methods"]
    stages = []
    for m in methods.values():
        for s in m.get("ms", {}):
            if s not in stages:
                stages.append(s)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["frame", "kind", "method", *METRIC_SERIES, *[f"{s}_ms" for s in stages], "skipped"])
    idx = metrics.get("frame_indices") or list(range(metrics["frames"]))
    kinds = metrics.get("kinds") or [""] * len(idx)
    for i, (t, k) in enumerate(zip(idx, kinds)):
        for name, m in methods.items():
            row = [t, k, name]
            for key in METRIC_SERIES:
                v = m[key][i] if key in m else None
                row.append("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6g}")
            for s in stages:
                v = m.get("ms", {}).get(s)
                row.append("" if v is None else f"{v[i]:.4f}")
            row.append(int(t in m.get("skipped_frames", [])))
            w.writerow(row)
    atomic_write_text(path, buf.getvalue())


def _caption_line_height(widths, line_height: int | None = None) -> int:
    return int(line_height or min(28, max(12, round(max(widths) / 12))))


def caption_strip(texts, widths, *, line_height: int | None = None, num_lines: int | None = None) -> np.ndarray:
    """uint8 [h, sum(widths), 3] a black strip with ``texts[i]`` written in white over the ``widths[i]`` pixels of
    panel i. The font is sized to the line height (default about a twelfth of the widest panel, 12 to 28 px);
    a caption too wide for its panel wraps at its " | " separators, and every panel gets the lines of the
    longest, so that the text stays legible on small images. ``num_lines`` fixes the number of lines (a longer
    caption's last line takes the rest, in a smaller font), for the frames of one video."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    lh = _caption_line_height(widths, line_height)
    (_, th1), _ = cv2.getTextSize("Ag", font, 1.0, 1)
    scale = 0.62 * lh / th1

    def fits(t, w):
        return cv2.getTextSize(t, font, scale, 1)[0][0] <= 0.94 * w

    panels = []
    for text, w in zip(texts, widths):
        lines: list[str] = []
        for part in str(text).split(" | "):
            if lines and fits(lines[-1] + " | " + part, w):
                lines[-1] += " | " + part
            else:
                lines.append(part)
        if num_lines is not None and len(lines) > max(1, num_lines):
            k = max(1, num_lines)
            lines = lines[: k - 1] + [" | ".join(lines[k - 1 :])]
        panels.append(lines)
    n = max(len(p) for p in panels) if num_lines is None else max(1, num_lines)
    strip = np.zeros((n * lh, int(sum(widths)), 3), np.uint8)
    x0 = 0
    for lines, w in zip(panels, widths):
        for k, line in enumerate(lines):
            sc = scale if fits(line, w) else scale * 0.94 * w / max(cv2.getTextSize(line, font, scale, 1)[0][0], 1)
            (_, th), _ = cv2.getTextSize(line, font, sc, 1)
            cv2.putText(
                strip,
                line,
                (x0 + max(2, int(0.03 * w)), k * lh + (lh + th) // 2),
                font,
                sc,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
        x0 += int(w)
    return strip


VIDEO_MIN_HEIGHT = 360
"""px: the side-by-side videos' panels are upscaled (nearest neighbour, no smoothing) by the smallest integer factor
that makes them at least this tall, so that a 160x96 render is watchable (640x384 per panel)."""


class SideBySideVideo:
    """An H.264 mp4 of [rendering | reference] frames under a caption strip, written to a temporary file and
    renamed on :meth:`close`. Panels shorter than ``min_height`` px are upscaled by an integer factor without
    smoothing (each pixel a block: what the method rendered, not an interpolation of it); :attr:`scale` is it."""

    def __init__(self, path, fps: float = 30.0, *, min_height: int = VIDEO_MIN_HEIGHT):
        self.min_height = int(min_height)
        self.scale: int | None = None
        self.size: tuple[int, int] | None = None
        """(width, height) of the video, once the first frame is written."""
        self.path = os.fspath(path)
        self.tmp = self.path + ".partial.mp4"
        self.fps = fps
        self._caption_lines: int | None = None
        self._container = None
        self._stream = None

    def write(self, render: np.ndarray, reference: np.ndarray | None, captions: tuple[str, str] | None = None) -> None:
        """Append one frame: render float [H,W,3] in [0,1] (or uint8), reference uint8 [H,W,3] or None (black);
        ``captions`` (left, right) are written in a strip above the two panels (:func:`caption_strip`; keep their
        line count the same over the frames: the video's size is fixed by its first frame)."""
        a = render if render.dtype == np.uint8 else (np.clip(render, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        b = np.zeros_like(a) if reference is None else np.asarray(reference, dtype=np.uint8)
        if self.scale is None:  # the first frame fixes it (the video's size)
            self.scale = max(1, -(-self.min_height // max(1, a.shape[0])))
        if self.scale > 1:
            k = self.scale
            a = np.repeat(np.repeat(a, k, axis=0), k, axis=1)
            b = np.repeat(np.repeat(b, k, axis=0), k, axis=1)
        img = np.concatenate([a, b], axis=1)
        if captions is not None:
            strip = caption_strip(captions, (a.shape[1], b.shape[1]), num_lines=self._caption_lines)
            if self._caption_lines is None:  # the first frame sets the strip's line count (the video's size)
                self._caption_lines = strip.shape[0] // _caption_line_height((a.shape[1], b.shape[1]))
            img = np.concatenate([strip, img], axis=0)
        H, W = img.shape[:2]
        img = np.pad(img, ((0, H % 2), (0, W % 2), (0, 0)), mode="edge")
        if self._container is None:
            self._container = av.open(self.tmp, "w", format="mp4")
            rate = max(1, int(round(self.fps or 30)))
            self._stream = self._container.add_stream("libx264", rate=rate)
            self._stream.width, self._stream.height = img.shape[1], img.shape[0]
            self.size = (img.shape[1], img.shape[0])
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": "18", "preset": "veryfast"}
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        for pkt in self._stream.encode(frame):
            self._container.mux(pkt)

    def close(self) -> None:
        if self._container is None:
            return
        for pkt in self._stream.encode():
            self._container.mux(pkt)
        self._container.close()
        self._container = None
        os.replace(self.tmp, self.path)
