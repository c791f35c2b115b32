"""What the viewer streams: the dataset, its keyframes and the options of the stream controller.

:class:`StreamSource` is the dataset side of :class:`~codgs_warp.viewer.player.StreamPlayer`: it builds the
:class:`~codgs_warp.stream.StreamController` of a preset (the first one at start-up, so that a bad dataset fails there;
a fresh one after a preset change or an error) and answers where a stream can restart (the keyframes it has).
"""

from __future__ import annotations

import os

import numpy as np

from ..gaussians import Gaussians
from ..stream import StreamController

__all__ = ["StreamSource"]


class StreamSource:
    """The dataset a viewer streams, and how.

    Args:
        dataset: a ``codgs_warp.io.Dataset``.
        device: Warp device of the update.
        keyframes: folder of keyframe PLYs ``%06d.ply`` (overrides the dataset's), as ``StreamController``.
        threads, decode_backend, on_missing_keyframe, on_misalignment: passed to ``StreamController``.
    """

    def __init__(
        self,
        dataset,
        device,
        *,
        keyframes=None,
        threads: int | None = None,
        decode_backend: str = "thread",
        on_missing_keyframe: str = "error",
        on_misalignment: str = "error",
    ):
        self.dataset = dataset
        self.device = device
        self.keyframes = keyframes
        self.threads = threads
        self.decode_backend = decode_backend
        self.on_missing_keyframe = on_missing_keyframe
        self.on_misalignment = on_misalignment

    def controller(self, preset: str) -> StreamController:
        """A fresh stream controller of the dataset with the update preset ``preset``."""
        return StreamController(
            self.dataset,
            preset,
            device=self.device,
            keyframes=self.keyframes,
            threads=self.threads,
            decode_backend=self.decode_backend,
            on_missing_keyframe=self.on_missing_keyframe,
            on_misalignment=self.on_misalignment,
        )

    def last_keyframe(self, index: int) -> int:
        """The last frame at or before ``index`` that the stream can restart from (a keyframe of the dataset, or of
        the ``keyframes`` folder); frame 0 when none is earlier."""
        if self.keyframes is not None:
            ks = [int(n[:-4]) for n in os.listdir(self.keyframes) if n.endswith(".ply") and n[:-4].isdigit()]
        else:
            ks = [int(k) for k in getattr(self.dataset, "keyframe_indices", [0])]
        earlier = [k for k in ks if k <= int(index)]
        return max(earlier) if earlier else 0

    def first_keyframe_means(self) -> np.ndarray | None:
        """float32 [N,3] centres of the stream's first keyframe (metres), None when it cannot be read."""
        try:
            if self.keyframes is not None:
                g = Gaussians.load_ply(os.path.join(self.keyframes, f"{0:06d}.ply"), device="cpu")
            else:
                g = self.dataset.load_keyframe(0, device="cpu")
        except (OSError, ValueError):
            return None
        return None if g is None else np.array(g.means_numpy(), copy=True)
