"""Decode the streams of several cameras in parallel, frame by frame, with optional read-ahead.

One :class:`~codgs_warp.codec.motion_vectors.MotionVectorReader` per camera. Backends:

- ``"thread"``: the decoders run on a ThreadPoolExecutor. FFmpeg releases the interpreter lock while it
  decodes, but the per-frame Python work does not; past about 4 threads nothing is gained (DESIGN.md).
- ``"process"``: worker processes, started with the *spawn* method (never fork: forking after threads have
  started can hang), each owning a fixed subset of the cameras; frames come back pickled through pipes.
  Scripts that use it need the usual ``if __name__ == "__main__":`` guard.

With ``prefetch=True`` the decode of frame t+1 is started as soon as frame t is handed out, so it overlaps
with whatever the caller does with frame t (the stream loop's GPU work).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal, Sequence

from .errors import CameraMismatchError, CodecError
from .motion_vectors import FrameMotion, MotionVectorReader


@dataclass(frozen=True, eq=False)
class MultiViewFrame:
    """One frame index across all cameras.

    index:     frame number (display order).
    kind:      "I" or "P" (all cameras agree, or the reader raised).
    motions:   list[FrameMotion], one per camera in the order of the reader's paths.
    decode_ms: wall-clock milliseconds from the start of the first camera's decode of this frame to the end
               of the last one (the decode itself, overlapped with the caller's work when prefetching).
    wait_ms:   milliseconds the caller's ``next()`` blocked waiting for it (about 0 when prefetch hid it).
    """

    index: int
    kind: str
    motions: list[FrameMotion]
    decode_ms: float
    wait_ms: float = 0.0


def _group(names, values) -> str:
    groups: dict = {}
    for n, v in zip(names, values):
        groups.setdefault(v, []).append(n)
    return "; ".join(f"{v}: {', '.join(ns)}" for v, ns in groups.items())


def _read_one(reader: MotionVectorReader):
    """Decode the next frame of one camera: (FrameMotion | None at the end, exception | None, t0, t1)."""
    t0 = time.monotonic()
    try:
        fm = reader.read()
        exc = None
    except BaseException as e:  # handed to the caller's thread, which raises it
        fm, exc = None, e
    return fm, exc, t0, time.monotonic()


class _ThreadBackend:
    def __init__(self, paths, with_images, on_error, workers):
        self.readers = []
        try:
            for p in paths:
                self.readers.append(MotionVectorReader(p, with_images=with_images, on_error=on_error))
        except BaseException:
            self.close()
            raise
        self.infos = [_info(r) for r in self.readers]
        # camera c is always decoded by task c % workers: one task per worker and frame, not one per camera
        self.groups = [list(range(w, len(self.readers), workers)) for w in range(workers)]
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="codgs-decode")

    def _read_group(self, cams):
        return [(c, _read_one(self.readers[c])) for c in cams]

    def submit(self):
        return [self.pool.submit(self._read_group, g) for g in self.groups]

    def wait(self, batch):
        results = [None] * len(self.readers)
        for fut in batch:
            for c, r in fut.result():
                results[c] = r
        return results

    def close(self):
        pool = getattr(self, "pool", None)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
        for r in self.readers:
            r.close()
        self.readers = []


def _info(reader: MotionVectorReader):
    return reader.num_frames, reader.width, reader.height, reader.fps


def _process_worker(conn, items, with_images, on_error):
    """Body of a spawned decode process: owns the readers of ``items`` [(camera index, path)]."""
    readers = {}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                for c, p in items:
                    readers[c] = MotionVectorReader(p, with_images=with_images, on_error=on_error)
                conn.send(("ok", {c: _info(r) for c, r in readers.items()}, [str(w.message) for w in caught]))
            except BaseException as e:
                conn.send(("error", _picklable(e), [str(w.message) for w in caught]))
                return
            del caught[:]
            while True:
                cmd = conn.recv()
                if cmd != "next":
                    break
                out = [(c, *_read_one(r)) for c, r in readers.items()]
                out = [(c, fm, _picklable(exc) if exc else None, t0, t1) for c, fm, exc, t0, t1 in out]
                conn.send(("frames", out, [str(w.message) for w in caught]))
                del caught[:]
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        for r in readers.values():
            r.close()
        conn.close()


def _picklable(e: BaseException) -> BaseException:
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


class _ProcessBackend:
    def __init__(self, paths, with_images, on_error, workers):
        ctx = mp.get_context("spawn")
        self.n = len(paths)
        self.procs, self.conns = [], []
        try:
            for w in range(workers):
                items = [(c, os.fspath(paths[c])) for c in range(w, len(paths), workers)]
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_process_worker, args=(child, items, with_images, on_error),
                                   name=f"codgs-decode-{w}", daemon=True)
                proc.start()
                child.close()
                self.procs.append(proc)
                self.conns.append(parent)
            self.infos = [None] * self.n
            for conn in self.conns:
                status, payload, msgs = self._recv(conn)
                for m in msgs:
                    warnings.warn(m, stacklevel=4)
                if status == "error":
                    raise payload
                for c, info in payload.items():
                    self.infos[c] = info
        except BaseException:
            self.close()
            raise

    def _recv(self, conn):
        try:
            return conn.recv()
        except (EOFError, OSError) as e:
            raise RuntimeError(
                "a decode worker process died (see its output above); with backend='process' the main script "
                "must guard its code with `if __name__ == '__main__':` (workers are spawned, not forked)"
            ) from e

    def submit(self):
        for conn in self.conns:
            conn.send("next")
        return True

    def wait(self, batch):
        results = [None] * self.n
        for conn in self.conns:
            status, out, msgs = self._recv(conn)
            for m in msgs:
                warnings.warn(m, stacklevel=4)
            for c, fm, exc, t0, t1 in out:
                results[c] = (fm, exc, t0, t1)
        return results

    def close(self):
        for conn in self.conns:
            try:
                conn.send("close")
            except (OSError, ValueError):
                pass
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
        for conn in self.conns:
            conn.close()
        self.procs, self.conns = [], []


class MultiViewReader:
    """Iterate several cameras' videos in lockstep as :class:`MultiViewFrame`.

    paths:       one video per camera (low-delay H.264, see ``encode_video``).
    names:       camera names for messages (default: the file names without suffix).
    with_images: also decode the RGB images (``FrameMotion.image``).
    threads:     parallel decoders (threads or processes); None: min(cameras, CPU count).
    prefetch:    start decoding frame t+1 as soon as frame t is returned.
    backend:     "thread" or "process" (spawned workers; see the module doc).
    on_error:    per-camera handling of frames that do not decode ("warn" | "raise", see MotionVectorReader).

    Raises CameraMismatchError, naming the cameras, when their containers list different frame counts (at
    construction) or when, at some frame, cameras end early or disagree on I/P. A frame that some camera's
    reader skipped (it did not decode) is dropped from every camera with a warning naming the files that lack
    it: the frame indices then jump, and the cameras stay in step. Errors of one camera's decoder (they name its file) are raised in the caller's thread.
    Use as a context manager or call ``close()``.
    """

    def __init__(self, paths: Sequence, *, names: Sequence[str] | None = None, with_images: bool = False,
                 threads: int | None = None, prefetch: bool = True,
                 backend: Literal["thread", "process"] = "thread", on_error: Literal["warn", "raise"] = "warn"):
        self.paths = [os.fspath(p) for p in paths]
        if not self.paths:
            raise ValueError("MultiViewReader needs at least one video path")
        if names is None:
            names = [os.path.splitext(os.path.basename(p))[0] for p in self.paths]
        self.names = [str(n) for n in names]
        if len(self.names) != len(self.paths):
            raise ValueError(f"MultiViewReader: {len(self.names)} names for {len(self.paths)} paths")
        if backend not in ("thread", "process"):
            raise ValueError(f"backend must be 'thread' or 'process', got {backend!r}")
        if threads is not None and (isinstance(threads, bool) or int(threads) < 1):
            raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
        self.backend_name = backend
        self.prefetch = bool(prefetch)
        self.threads = min(int(threads) if threads else (os.cpu_count() or 1), len(self.paths))
        self._backend = None
        self._pending = None
        self._done = False
        self._queues: list[list[FrameMotion]] = [[] for _ in self.paths]  # decoded, not yet handed out, per camera
        self._ended = [False] * len(self.paths)

        cls = _ThreadBackend if backend == "thread" else _ProcessBackend
        self._backend = cls(self.paths, with_images, on_error, self.threads)
        try:
            counts = [i[0] for i in self._backend.infos]
            if None not in counts and len(set(counts)) > 1:
                raise CameraMismatchError(
                    f"{self._odd_paths(counts)}: cameras disagree on frame count: {_group(self.names, [f'{c} frames' for c in counts])}"
                )
        except BaseException:
            self.close()
            raise
        self.num_frames = counts[0] if None not in counts else None
        """Frame count that all cameras' containers list (None where some container does not say)."""
        self.sizes = [(i[1], i[2]) for i in self._backend.infos]
        """(width, height) per camera."""
        fps = [i[3] for i in self._backend.infos]
        if len({round(f, 3) for f in fps if f}) > 1:
            warnings.warn(f"cameras disagree on fps: {_group(self.names, fps)}", stacklevel=2)
        self.fps = fps[0]

    def __iter__(self):
        return self

    def __next__(self) -> MultiViewFrame:
        if self._done or self._backend is None:
            raise StopIteration
        try:
            frame = self._next_aligned()
        except BaseException:
            self._done = True
            raise
        if frame is None:
            self._done = True
            raise StopIteration
        if self.prefetch and self._pending is None:
            self._pending = self._backend.submit()
        return frame

    def _read_batch(self) -> None:
        """Decode one more frame of every camera into the per-camera queues (ended cameras read None)."""
        batch = self._pending if self._pending is not None else self._backend.submit()
        self._pending = None
        t = time.monotonic()
        results = self._backend.wait(batch)
        self._wait_ms += (time.monotonic() - t) * 1e3
        for name, (_, exc, _, _) in zip(self.names, results):
            if exc is not None:
                if isinstance(exc, CodecError):
                    raise exc
                raise RuntimeError(f"camera {name}: decoding failed: {type(exc).__name__}: {exc}") from exc
        for c, (fm, _, _, _) in enumerate(results):
            if fm is None:
                self._ended[c] = True
            elif not self._ended[c]:
                self._queues[c].append(fm)
        self._span = (min(r[2] for r in results), max(r[3] for r in results))

    def _next_aligned(self) -> MultiViewFrame | None:
        """The next frame index that every camera has. A frame that did not decode in some camera (its reader
        skipped it with a warning) is dropped from the others with a warning naming the files that lack it, and
        the cameras that are ahead wait in their queues."""
        self._wait_ms = 0.0
        while True:
            if any(not q and not e for q, e in zip(self._queues, self._ended)):
                self._read_batch()
                continue
            heads = [q[0] if q else None for q in self._queues]
            if all(h is None for h in heads):
                return None
            ended = [h is None for h in heads]
            if any(ended):
                raise CameraMismatchError(
                    f"{self._odd_paths(ended)}: cameras disagree on frame count: "
                    + _group(self.names, ["ended" if e else f"have frame {h.index}" for e, h in zip(ended, heads)])
                )
            indices = [h.index for h in heads]
            t = min(indices)
            if max(indices) != t:
                lacking = [p for p, i in zip(self.paths, indices) if i != t]
                having = [n for n, i in zip(self.names, indices) if i == t]
                warnings.warn(f"{', '.join(lacking)}: frame {t} did not decode; dropped from cameras {', '.join(having)} "
                              "as well (the cameras must stay in step)", stacklevel=3)
                for q, i in zip(self._queues, indices):
                    if i == t:
                        q.pop(0)
                continue
            kinds = [h.kind for h in heads]
            if len(set(kinds)) > 1:
                raise CameraMismatchError(
                    f"{self._odd_paths(kinds)}: cameras disagree on the I/P pattern at frame {t}: "
                    + _group(self.names, [f"{k}-frame" for k in kinds])
                )
            fms = [q.pop(0) for q in self._queues]
            t0, t1 = self._span
            return MultiViewFrame(t, kinds[0], fms, (t1 - t0) * 1e3, self._wait_ms)

    def read(self) -> MultiViewFrame | None:
        """The next frame of all cameras, or None at the end."""
        return next(self, None)

    def _odd_paths(self, values) -> str:
        """The files of the cameras whose value differs from the most common one (the first when tied), for
        messages that name the file at fault."""
        counts: dict = {}
        for v in values:
            counts[v] = counts.get(v, 0) + 1
        common = max(counts, key=lambda v: counts[v])
        return ", ".join(p for p, v in zip(self.paths, values) if v != common)

    def close(self) -> None:
        """Stop the decoders (waits for a read-ahead in flight) and release the files."""
        self._done = True
        backend, self._backend = self._backend, None
        if backend is not None:
            if self._pending is not None:
                try:
                    backend.wait(self._pending)
                except Exception:
                    pass
                self._pending = None
            backend.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self):
        return (f"MultiViewReader({len(self.paths)} cameras, frames={self.num_frames}, "
                f"backend={self.backend_name!r}, threads={self.threads})")
