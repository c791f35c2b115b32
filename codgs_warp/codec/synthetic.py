"""Small procedural test videos for the codec: natural-image-like textures moved by known amounts.

Used by the codec tests and ``benchmarks/decode.py``. The texture has detail at many scales (octaves of
smoothed noise with a 1/f-like spectrum) plus sharp edges (random rectangles and discs), so that x264's
motion search behaves as on camera footage, not as on white noise (which it cannot match) or flat colour
(where any vector fits).
"""

from __future__ import annotations

import cv2
import numpy as np


def make_texture(height: int, width: int, *, seed: int = 0, octaves: int = 6, edges: int = 24) -> np.ndarray:
    """float32 [height, width] texture in [0, 1]: multi-octave smoothed noise plus hard-edged shapes."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((height, width), np.float32)
    for o in range(octaves):
        step = 2 ** (o + 1)  # coarser octaves weigh more: amplitude ~ step^0.35
        gh, gw = height // step + 3, width // step + 3
        noise = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(noise, (gw * step, gh * step), interpolation=cv2.INTER_CUBIC)
        tex += up[step : step + height, step : step + width] * step**0.35
    tex = (tex - tex.mean()) / (tex.std() + 1e-6) * 0.16 + 0.5
    for _ in range(edges):
        value = float(rng.uniform(0.0, 1.0))
        if rng.random() < 0.5:
            x0, y0 = int(rng.integers(0, width)), int(rng.integers(0, height))
            w, h = int(rng.integers(8, max(9, width // 4))), int(rng.integers(8, max(9, height // 4)))
            tex[y0 : y0 + h, x0 : x0 + w] = 0.6 * tex[y0 : y0 + h, x0 : x0 + w] + 0.4 * value
        else:
            mask = np.zeros((height, width), np.uint8)
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.circle(mask, centre, int(rng.integers(4, max(5, min(width, height) // 6))), 1, -1)
            tex[mask > 0] = 0.6 * tex[mask > 0] + 0.4 * value
    return np.clip(tex, 0.0, 1.0)


def colorize(tex: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """float32 [H, W, 3] colour version of a [H, W] texture (a random smooth tint per channel)."""
    rng = np.random.default_rng(seed)
    gains = rng.uniform(0.6, 1.0, 3).astype(np.float32)
    offs = rng.uniform(0.0, 0.2, 3).astype(np.float32)
    return np.clip(tex[..., None] * gains + offs * (1 - tex[..., None]), 0.0, 1.0)


def shifted_view(texture: np.ndarray, shift_xy, out_hw) -> np.ndarray:
    """uint8 [h, w, 3] window of ``texture`` ([H, W] or [H, W, 3] float in [0, 1]) moved by ``shift_xy`` pixels.

    Content moves by +shift: output pixel (u, v) shows texture point (u - sx + m, v - sy + m), where the
    margin m = ((H - h) / 2, (W - w) / 2) keeps the window inside the texture. Bicubic resampling.
    """
    h, w = out_hw
    H, W = texture.shape[:2]
    mx, my = (W - w) / 2.0, (H - h) / 2.0
    sx, sy = float(shift_xy[0]), float(shift_xy[1])
    M = np.float32([[1, 0, mx - sx], [0, 1, my - sy]])
    img = cv2.warpAffine(
        texture.astype(np.float32),
        M,
        (w, h),
        flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT,
    )
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def translating_frames(height: int, width: int, frames: int, velocity_xy, *, seed: int = 0, margin: int | None = None):
    """uint8 [frames, height, width, 3] of a textured plane translated by ``velocity_xy`` pixels per frame.

    Frame t shows the content shifted by t * velocity: a block at ``dst`` in frame t came from
    ``dst - velocity`` in frame t-1, so the decoder's backward motion is ``-velocity``.
    """
    vx, vy = float(velocity_xy[0]), float(velocity_xy[1])
    if margin is None:
        margin = int(np.ceil(max(abs(vx), abs(vy)) * frames)) + 16
    tex = colorize(make_texture(height + 2 * margin, width + 2 * margin, seed=seed), seed=seed)
    return np.stack([shifted_view(tex, (vx * t, vy * t), (height, width)) for t in range(frames)])
