"""The viewer's playback: the stream on a background thread, a frame history and one playhead shared by every tab.

:class:`StreamPlayer` runs :meth:`codgs_warp.stream.StreamController.stream` on a producer thread and keeps each
streamed frame in a :class:`~codgs_warp.viewer.history.FrameHistory`; a clock thread moves the playhead through
the kept frames at the dataset's frame rate times ``speed``. The producer runs only a few frames ahead of the
playhead (``lookahead`` while playing, none while paused), so pausing also pauses the computation.

* play / pause / step / seek move the playhead (seeking and stepping pause);
* at the last frame, with ``loop``, playback starts again at the first frame: from memory when every frame is
  still held, otherwise by streaming again;
* :meth:`StreamPlayer.set_preset` restarts the stream with another update preset from the last I-frame at or
  before the playhead (frames from there on are dropped and recomputed; the playhead stays on its frame);
* a stream error (a damaged file, a missing keyframe) stops the producer and is reported in :attr:`error`; the
  frames already held can still be watched.

Nothing here depends on the browser: the viewer's server (:mod:`codgs_warp.viewer.app`) listens through
:meth:`StreamPlayer.add_listener`.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
import traceback
from typing import Callable

import numpy as np

from .._warp import get_device
from ..codec import FrameMotion
from ..config import PRESETS, UpdateConfig
from ..io import open_dataset
from .history import FrameHistory, HistoryFrame, gaussians_nbytes
from .source import StreamSource

__all__ = ["StreamPlayer", "PRESET_NAMES"]

PRESET_NAMES = tuple(PRESETS)
"""The update presets the viewer offers: those of ``codgs_warp.config.PRESETS``."""


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return msg


class StreamPlayer:
    """Streams a dataset for the viewer.

    Args:
        dataset: a ``codgs_warp.io.Dataset`` or a path (opened with ``open_dataset``).
        preset: update preset, "light" | "medium" | "heavy".
        device: Warp device of the update and of the viewer's renders (None: CUDA when present).
        keyframes: folder of keyframe PLYs ``%06d.ply`` (overrides the dataset's), as ``StreamController``.
        frames: stream only the first N frames.
        history_mb: memory for the kept frames (see :mod:`codgs_warp.viewer.history`), MiB.
        speed: playback speed, a multiple of the dataset's frame rate.
        loop: start again at the first frame after the last.
        playing: start playing (False: paused on the first frame).
        lookahead: frames the producer may run ahead of the playhead while playing.
        threads, decode_backend, on_missing_keyframe, on_misalignment: passed to ``StreamController`` (a failed
            alignment check stops the stream with its error by default; "warn" streams on).
    """

    def __init__(
        self,
        dataset,
        preset: str = "medium",
        *,
        device=None,
        keyframes=None,
        frames: int | None = None,
        history_mb: float = 1024.0,
        speed: float = 1.0,
        loop: bool = True,
        playing: bool = True,
        lookahead: int = 2,
        threads: int | None = None,
        decode_backend: str = "thread",
        on_missing_keyframe: str = "error",
        on_misalignment: str = "error",
    ):
        if isinstance(dataset, (str, os.PathLike)):
            dataset = open_dataset(dataset)
        if preset not in PRESET_NAMES:
            raise ValueError(f"unknown preset {preset!r}: choose from {', '.join(PRESET_NAMES)}")
        if not (history_mb > 0 and math.isfinite(history_mb)):
            raise ValueError(f"--history-mb must be a positive number of MiB, got {history_mb}")
        self.source = StreamSource(
            dataset,
            get_device(device),
            keyframes=keyframes,
            threads=threads,
            decode_backend=decode_backend,
            on_missing_keyframe=on_missing_keyframe,
            on_misalignment=on_misalignment,
        )
        """The dataset, its keyframes and the controller's options (:class:`~codgs_warp.viewer.source.StreamSource`)."""
        self.dataset = dataset
        self.device = self.source.device
        self.keyframes = keyframes
        self.num_frames = _frame_count(dataset, frames)
        self.fps = float(getattr(dataset, "fps", None) or 30.0)
        self.lookahead = max(0, int(lookahead))
        self.history = FrameHistory(history_mb * 1024 * 1024)
        self.train = dataset.train
        self.test = dataset.test
        self.background = tuple(float(x) for x in getattr(dataset, "background", (0.0, 0.0, 0.0)))
        # the first controller is built here so that a bad dataset fails at start-up, not in the thread
        self._ctl = self.source.controller(preset)
        self._init_shared_state(preset, playing, speed, loop)
        self.error: str | None = None
        """One line: why the stream stopped early (None while it is fine)."""
        self.device_lock = threading.RLock()
        """Held around every use of the Warp device in the viewer (a frame of the stream, a render): Warp's CPU tile
        kernels share one process-wide scratch arena, so two of them must never run at once."""
        self._listeners: list[Callable[[], None]] = []
        self._threads: list[threading.Thread] = []

    def _init_shared_state(self, preset: str, playing: bool, speed: float, loop: bool) -> None:
        """The state the controls, the producer and the clock share, guarded by ``_cond``: the playhead (playing,
        speed, loop, the frame shown and the one it heads for) and the producer's runs (preset, restart, progress)."""
        self._cond = threading.Condition(threading.RLock())
        self._preset = preset
        self._playing = bool(playing)
        self._speed = 1.0
        self.speed = speed
        self._loop = bool(loop)
        self._target = 0  # the frame the playhead is heading for
        self._current: HistoryFrame | None = None
        self._restart: int | None = None  # start frame of a requested restart
        self._restarting_from: int | None = None  # set while a restart has not produced its first frame
        self._run = 0
        self._produced = -1  # last frame the current run yielded
        self._run_done = False
        self._stopping = False
        self._next_time = 0.0

    # ------------------------------------------------------------------ state
    @property
    def current(self) -> HistoryFrame | None:
        """The frame on display (it may already have left the history)."""
        with self._cond:
            return self._current

    @property
    def playing(self) -> bool:
        return self._playing

    @property
    def preset(self) -> str:
        return self._preset

    @property
    def loop(self) -> bool:
        return self._loop

    @loop.setter
    def loop(self, value: bool) -> None:
        with self._cond:
            self._loop = bool(value)
            self._cond.notify_all()
        self._notify()

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, value: float) -> None:
        v = float(value)
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"playback speed must be positive, got {value}")
        with self._cond:
            self._speed = v
            self._cond.notify_all()

    def status(self) -> dict:
        """What the panel shows: playing, speed, loop, preset, current frame, kept frames, memory, restart, error."""
        with self._cond:
            idx = self.history.indices()
            cur = self._current
            return {
                "playing": self._playing,
                "speed": self._speed,
                "loop": self._loop,
                "preset": self._preset,
                "frame": None if cur is None else cur.index,
                "target": self._target,
                "num_frames": self.num_frames,
                "kept": (idx[0], idx[-1], len(idx)) if idx else None,
                "history_bytes": self.history.nbytes,
                "history_limit": self.history.limit_bytes,
                "evicted": self.history.evicted,
                "restarting_from": self._restarting_from,
                "produced": self._produced,
                "run": self._run,
                "error": self.error,
            }

    def add_listener(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (from a player thread) whenever the displayed frame or the status changes."""
        self._listeners.append(callback)

    def _notify(self) -> None:
        for cb in list(self._listeners):
            try:
                cb()
            except Exception as e:  # noqa: BLE001 - a listener must not stop the playback
                sys.stderr.write(f"codgs-warp: warning: viewer listener failed: {_one_line(e)}\n")

    def last_keyframe(self, index: int) -> int:
        """The last frame at or before ``index`` that the stream can restart from (a keyframe of the dataset, or of
        the ``keyframes`` folder); frame 0 when none is earlier."""
        return self.source.last_keyframe(index)

    def first_keyframe_means(self) -> np.ndarray | None:
        """float32 [N,3] centres of the stream's first keyframe (metres), None when it cannot be read: where the
        viewer aims its first camera and how large it draws the frustums."""
        return self.source.first_keyframe_means()

    # ------------------------------------------------------------------ controls
    def play(self) -> None:
        with self._cond:
            if not self._playing:
                self._playing = True
                self._next_time = 0.0
                if self._current is not None and self._current.index >= self.num_frames - 1 and not self._loop:
                    self._target = 0  # play again from the start
            self._cond.notify_all()
        self._notify()

    def pause(self) -> None:
        with self._cond:
            self._playing = False
            if self._current is not None:
                self._target = self._current.index
            self._cond.notify_all()
        self._notify()

    def step(self, delta: int = 1) -> None:
        """Pause and move ``delta`` frames (forward ones are streamed when not held yet; backward ones go to the
        nearest earlier frame held)."""
        with self._cond:
            # paused, steps add up from the frame asked for last (clicks can come faster than frames are streamed)
            cur = self._current.index if self._current is not None and self._playing else self._target
            self._playing = False
            if delta > 0:
                self._target = min(cur + int(delta), self.num_frames - 1)
            else:
                earlier = [i for i in self.history.indices() if i <= cur + int(delta)]
                self._target = earlier[-1] if earlier else cur
            self._cond.notify_all()
        self._notify()

    def seek(self, index: int) -> None:
        """Pause and show the held frame nearest to ``index``."""
        with self._cond:
            self._playing = False
            near = self.history.nearest(int(index))
            if near is not None:
                self._target = near
            self._cond.notify_all()
        self._notify()

    def set_preset(self, preset: str) -> None:
        """Restart the stream with ``preset`` from the last I-frame at or before the playhead."""
        if preset not in PRESET_NAMES:
            raise ValueError(f"unknown preset {preset!r}: choose from {', '.join(PRESET_NAMES)}")
        with self._cond:
            if preset == self._preset and self._restart is None:
                return
            cur = self._current.index if self._current is not None else self._target
            k = self.last_keyframe(cur)
            self._preset = preset
            self.history.drop_from(k)
            self._target = max(cur, k)
            self.error = None
            self._request_restart(k)
            self._cond.notify_all()
        self._notify()

    def _request_restart(self, start: int) -> None:
        self._restart = int(start)
        self._restarting_from = int(start)
        self._produced = int(start) - 1
        self._cond.notify_all()

    def _held(self, index: int) -> HistoryFrame | None:
        """The held frame ``index`` if it was computed with the current preset (others count as missing)."""
        f = self.history.get(index)
        return f if f is not None and f.preset == self._preset else None

    # ------------------------------------------------------------------ threads
    def start(self) -> None:
        """Start the producer and clock threads (daemons; :meth:`stop` ends them)."""
        if self._threads:
            return
        for name, fn in (("codgs-view-stream", self._producer), ("codgs-view-clock", self._clock)):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, timeout: float = 60.0) -> list[str]:
        """Stop both threads (the stream stops after its current frame, closing its decoders) and wait for them, up to
        ``timeout`` seconds; returns the names of those still alive then (none in the normal case)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        end = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, end - time.monotonic()))
        return [t.name for t in self._threads if t.is_alive()]

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` holds (checked on every change) or ``timeout`` seconds pass; for tests and
        scripts."""
        end = time.monotonic() + timeout
        with self._cond:
            while not predicate():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
            return True

    def _wants_more(self, produced: int) -> bool:
        ahead = self.lookahead if self._playing else 0
        return produced + 1 < self.num_frames and produced < self._target + ahead

    def _producer(self) -> None:
        """The producer thread: one run of the stream after the other (a run ends at the last frame, at a restart or
        at an error), each from its start frame with the preset asked for then."""
        start = 0
        ctl = self._ctl
        while True:
            with self._cond:
                while not self._stopping and self._restart is None and (self._run_done or self.error is not None):
                    self._cond.wait(0.5)
                if self._stopping:
                    return
                if self._restart is not None:
                    start, self._restart = self._restart, None
                self._run += 1
                run, preset = self._run, self._preset
                self._run_done = False
            try:
                if ctl is None or ctl.config != UpdateConfig.preset(preset):
                    ctl = self.source.controller(preset)
                self._play_run(ctl, run, preset, start)
            except Exception as e:  # noqa: BLE001 - reported in the panel and on stderr; the server goes on
                if os.environ.get("CODGS_WARP_DEBUG") == "1":
                    traceback.print_exc()
                with self._cond:
                    self.error = _one_line(e)
                    self._restarting_from = None
                    self._cond.notify_all()
                sys.stderr.write(f"codgs-warp: error: view: the stream stopped: {self.error}\n")
                self._notify()
                ctl = None  # a later run builds a fresh controller

    def _play_run(self, ctl, run: int, preset: str, start: int) -> None:
        key = None
        gen = ctl.stream(self.num_frames, start=start)
        try:
            while True:
                with self.device_lock:
                    fr = next(gen, None)
                    if fr is None:
                        break
                    if fr.keyframe or key is None:
                        key = (run, fr.index)
                        base = ctl.gaussians.copy()  # the keyframe as loaded: the update moves ctl.gaussians in place
                        base_nbytes = gaussians_nbytes(base)
                    entry = _snapshot(ctl, fr, key, preset, run)
                entry.base, entry.base_nbytes = base, base_nbytes
                with self._cond:
                    if self._restart is not None or self._stopping:
                        return
                    self.history.add(entry, keep=(self._target, None if self._current is None else self._current.index))
                    self._produced = fr.index
                    self._restarting_from = None
                    self._cond.notify_all()
                    while not self._stopping and self._restart is None and not self._wants_more(fr.index):
                        self._cond.wait(0.5)
                    if self._stopping or self._restart is not None:
                        return
            with self._cond:
                self._run_done = True
                self._cond.notify_all()
        finally:
            with self.device_lock:
                gen.close()

    def _clock(self) -> None:
        while True:
            changed = False
            with self._cond:
                if self._stopping:
                    return
                now = time.monotonic()
                period = 1.0 / (self.fps * self._speed)
                cur = self._current.index if self._current is not None else None
                if self._playing and cur is not None and cur == self._target and now >= self._next_time:
                    if cur + 1 < self.num_frames:
                        self._target = cur + 1
                    elif self._loop:
                        self._target = 0
                    else:
                        self._playing = False
                        changed = True
                    self._cond.notify_all()
                f = self._held(self._target)
                if f is None and self._restart is None and self.error is None and self._produced >= self._target:
                    # streamed before but no longer held (memory limit, another preset): stream it again
                    self._request_restart(self.last_keyframe(self._target))
                if f is not None and f is not self._current:
                    self._current = f
                    self._next_time = now + period
                    changed = True
                wait = max(0.005, min(0.05, self._next_time - now)) if self._playing else 0.1
                if not changed:
                    self._cond.wait(wait)
            if changed:
                self._notify()


def _frame_count(dataset, frames: int | None) -> int:
    """The frames to stream: all of the dataset's, or the first ``frames``; ValueError when that is none."""
    total = int(dataset.num_frames) if frames is None else min(int(frames), int(dataset.num_frames))
    if total <= 0:
        raise ValueError(f"{getattr(dataset, 'root', 'dataset')}: nothing to stream ({total} frames)")
    return total


def _kept_vectors(m) -> FrameMotion:
    """One camera's blocks as the history keeps them: the vectors copied (the reader's may be views of the decoders'
    shared memory, rewritten two frames later) and no picture (the overlay draws over a render)."""
    return FrameMotion(m.index, m.kind, np.array(m.dst), np.array(m.src), np.array(m.size), None)


def _snapshot(ctl, fr, key: tuple, preset: str, run: int) -> HistoryFrame:
    """What the viewer keeps of one streamed frame (host copies; the controller moves its Gaussians next frame)."""
    g = ctl.gaussians
    mf = fr.methods["codec"]
    metrics = {
        "psnr": float(mf.psnr),
        "ssim": float(mf.ssim),
        "psnr_per_camera": [float(v) for v in mf.psnr_per_camera],
        "ssim_per_camera": [float(v) for v in mf.ssim_per_camera],
        "motion_error_mm": float(mf.motion_error_mm),
    }
    entry = HistoryFrame(
        index=int(fr.index),
        kind=str(fr.kind),
        keyframe=key,
        preset=preset,
        means=np.array(g.means_numpy(), dtype=np.float32, copy=True),
        quats=np.array(g.quats_numpy(), dtype=np.float32, copy=True),
        ms={k: float(v) for k, v in mf.ms.items()},
        metrics=metrics,
        stats=mf.stats,
        skipped=bool(mf.skipped),
        run=run,
    )
    up = ctl.updater
    if fr.kind == "P" and not fr.keyframe and mf.stats is not None and up is not None:
        entry.motions = [_kept_vectors(m) for m in ctl.motions or []]
        ps, pd, cam = up.correspondences()
        entry.correspondences = (ps.astype(np.float32), pd.astype(np.float32), cam.astype(np.int32))
        entry.voxel_fields = [up.voxel_field(s) for s in range(len(up.scales_m))]
    return entry
