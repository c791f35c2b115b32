"""Decode the streams of several cameras in parallel, frame by frame, with optional read-ahead.

One :class:`~codgs_warp.codec.motion_vectors.MotionVectorReader` per camera. Backends:

- ``"thread"``: the decoders run on a ThreadPoolExecutor. FFmpeg releases the interpreter lock while it
  decodes, but the per-frame Python work does not; past about 4 threads nothing is gained (DESIGN.md).
- ``"process"``: worker processes, started with the *spawn* method (never fork: forking after threads have
  started can hang), each owning a fixed subset of the cameras; the motion vectors (and images) come back
  through one shared-memory block per worker (two slots, so that a worker decodes frame t+1 while the caller
  reads frame t), and only a small header per camera goes through the pipe. With ``copy=False`` the caller gets
  read-only views of the shared slot and allocates nothing per frame. Scripts that use it need the usual
  ``if __name__ == "__main__":`` guard.

Unless images are asked for, the decoders skip H.264's deblocking filter (``skip_loop_filter``): the motion
vectors are the same, and nothing looks at the pictures.

With ``prefetch=True`` the decode of frame t+1 is started as soon as frame t is handed out, so it overlaps
with whatever the caller does with frame t (the stream loop's GPU work).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Literal, Sequence

import numpy as np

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
    def __init__(self, paths, with_images, on_error, workers, skip_loop_filter=None, copy=True):
        self.readers = []
        try:
            for p in paths:
                self.readers.append(
                    MotionVectorReader(p, with_images=with_images, on_error=on_error, skip_loop_filter=skip_loop_filter)
                )
        except BaseException:
            self.close()
            raise
        self.infos = [_info(r) for r in self.readers]
        # camera c is always decoded by task c % workers: one task per worker and frame, not one per camera
        self.groups = [list(range(w, len(self.readers), workers)) for w in range(workers)]
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="codgs-decode")

    def _read_group(self, cams):
        return [(c, _read_one(self.readers[c])) for c in cams]

    def protect(self, queues) -> None:
        """Nothing to do: every frame has arrays of its own."""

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


# --- process backend: frames come back through shared memory ------------------------------------------------
#
# Each worker owns one shared-memory block of two slots (double buffering): batch k (the k-th "next" a worker
# receives) is written into slot k % 2, so the worker can decode batch k+1 while the caller still reads batch k.
# The pipe carries only a small header per camera (frame index, kind, byte offset, block count, image shape);
# the arrays lie in the slot, per camera: dst float32 [M,2], src float32 [M,2], size int32 [M,2], then the uint8
# [H,W,3] image when images are decoded, each at a 64-byte aligned offset. A frame that needs more than a slot
# holds makes the worker create a larger block (1.5x what it needs) and name it in that batch's header; the parent
# maps every block as soon as it is named and removes its name at once (the memory lives while a process maps it,
# and no name outlives the reader, whatever happens to the processes).

_ALIGN = 64
_MV_BYTES = 24
"""Bytes per motion vector in a slot: dst and src float32 [2], size int32 [2]."""
_MVS_PER_MACROBLOCK = 4
"""Initial slot capacity in motion vectors per 16x16 macroblock (8x8 partitions everywhere); a frame with finer
partitions (H.264 allows 16 per macroblock) grows the block once."""
_SLOT_BYTES: int | None = None
"""A fixed initial slot size in bytes for every worker (None: from the streams' sizes); the tests set it small to
exercise the growth."""


def _aligned(n: int) -> int:
    return -(-int(n) // _ALIGN) * _ALIGN


def _camera_bytes(m: int, image_shape) -> int:
    """Slot bytes of one camera's frame: its ``m`` motion vectors (three arrays) and optional image."""
    b = 3 * _aligned(8 * m)
    if image_shape is not None:
        b += _aligned(int(np.prod(image_shape)))
    return b


def _initial_slot_bytes(infos, with_images: bool) -> int:
    total = 0
    for _, w, h, _ in infos:
        mbs = (-(-int(w) // 16)) * (-(-int(h) // 16))
        total += _camera_bytes(_MVS_PER_MACROBLOCK * mbs, (h, w, 3) if with_images else None)
    return max(total, 4096)


class _Block(shared_memory.SharedMemory):
    """The parent's mapping of a worker's block, unmapped only when the last reference to it goes.

    NumPy views of ``buf`` hold no buffer export (NumPy keeps a reference to the memoryview instead), so
    ``SharedMemory.close()`` would unmap the memory under a live view; this class never unmaps explicitly: its
    ``close()`` only closes the file descriptor, and the mapping lives while this object or a view of ``buf`` does
    (frames kept by a ``copy=False`` caller stay readable)."""

    def close(self):
        fd = getattr(self, "_fd", -1)
        if fd >= 0:
            os.close(fd)
            self._fd = -1

    def __del__(self):
        try:
            self.close()
        except OSError:
            pass


class _WorkerBlock:
    """The worker's side: creates the block, grows it, writes a batch into a slot."""

    def __init__(self, slot_bytes: int):
        self.slot_bytes = 0
        self.shm = None
        self._grow(slot_bytes)

    def _grow(self, slot_bytes: int) -> None:
        slot_bytes = -(-int(slot_bytes) // 4096) * 4096
        new = shared_memory.SharedMemory(create=True, size=2 * slot_bytes)
        old, self.shm, self.slot_bytes = self.shm, new, slot_bytes
        if old is not None:
            old.close()  # the parent has mapped it (and removed its name) when it was announced

    def write(self, k: int, frames) -> tuple[list, tuple | None]:
        """Write the FrameMotion list ``frames`` (None for an ended camera) into slot k % 2.

        Returns (one header per frame: (index, kind, offset, M, image shape | None) or None, the (name, slot
        bytes) of a block created for this batch or None)."""
        need = sum(
            _camera_bytes(fm.num_blocks, None if fm.image is None else fm.image.shape)
            for fm in frames
            if fm is not None
        )
        grown = None
        if need > self.slot_bytes:
            self._grow(max(need, int(self.slot_bytes * 1.5)) + need // 2)
            grown = (self.shm.name, self.slot_bytes)
        base = (k % 2) * self.slot_bytes
        buf = np.ndarray((2 * self.slot_bytes,), np.uint8, buffer=self.shm.buf)
        heads, off = [], 0
        try:
            for fm in frames:
                if fm is None:
                    heads.append(None)
                    continue
                m = fm.num_blocks
                start = off
                for a, dt in ((fm.dst, np.float32), (fm.src, np.float32), (fm.size, np.int32)):
                    if m:
                        buf[base + off : base + off + 8 * m] = (
                            np.ascontiguousarray(a, dtype=dt).reshape(-1).view(np.uint8)
                        )
                    off += _aligned(8 * m)
                shape = None
                if fm.image is not None:
                    img = np.ascontiguousarray(fm.image, dtype=np.uint8)
                    shape = tuple(int(x) for x in img.shape)
                    buf[base + off : base + off + img.size] = img.reshape(-1)
                    off += _aligned(img.size)
                heads.append((fm.index, fm.kind, start, m, shape))
        finally:
            del buf  # no view of the block outlives the write (it may be closed at the next growth)
        return heads, grown

    def close(self) -> None:
        if self.shm is not None:
            self.shm.close()
            self.shm = None


def _process_worker(conn, items, with_images, on_error, skip_loop_filter, slot_bytes):
    """Body of a spawned decode process: owns the readers of ``items`` [(camera index, path)] and one shared-memory
    block (see above). ``slot_bytes``: the initial slot size (None: from the streams' sizes)."""
    readers = {}
    block = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                for c, p in items:
                    readers[c] = MotionVectorReader(
                        p, with_images=with_images, on_error=on_error, skip_loop_filter=skip_loop_filter
                    )
                infos = {c: _info(r) for c, r in readers.items()}
                block = _WorkerBlock(slot_bytes or _initial_slot_bytes(infos.values(), with_images))
                conn.send(("ok", infos, [str(w.message) for w in caught], (block.shm.name, block.slot_bytes)))
            except BaseException as e:
                conn.send(("error", _picklable(e), [str(w.message) for w in caught], None))
                return
            del caught[:]
            k = 0
            while True:
                cmd = conn.recv()
                if cmd != "next":
                    break
                out = [(c, *_read_one(r)) for c, r in readers.items()]
                try:
                    heads, grown = block.write(k, [fm for _, fm, _, _, _ in out])
                except BaseException as e:  # e.g. no memory for a larger block: every camera reports it
                    heads, grown = [None] * len(out), None
                    out = [(c, None, e, t0, t1) for c, _, _, t0, t1 in out]
                k += 1
                msg = [(c, h, _picklable(exc) if exc else None, t0, t1) for (c, _, exc, t0, t1), h in zip(out, heads)]
                conn.send(("frames", msg, [str(w.message) for w in caught], grown))
                del caught[:]
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        for r in readers.values():
            r.close()
        if block is not None:
            block.close()
        conn.close()


def _picklable(e: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


class _ProcessBackend:
    """Spawned decode workers; see the section comment above for the shared-memory layout.

    ``copy=True``: each batch is copied out of the slot into one new buffer per worker (the frames stay valid
    for good). ``copy=False``: the FrameMotion arrays are read-only views of the slot, valid until the reader
    returns the frame after next's batch, i.e. until the next frame is handed out (see MultiViewReader)."""

    def __init__(self, paths, with_images, on_error, workers, skip_loop_filter=None, copy=True):
        ctx = mp.get_context("spawn")
        slot_bytes = _SLOT_BYTES
        self.n = len(paths)
        self.copy = bool(copy)
        self.procs, self.conns, self.blocks, self.slot_bytes = [], [], [], []
        self.batches = 0  # batches submitted; batch k lies in slot k % 2
        try:
            for w in range(workers):
                items = [(c, os.fspath(paths[c])) for c in range(w, len(paths), workers)]
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_process_worker,
                    args=(child, items, with_images, on_error, skip_loop_filter, slot_bytes),
                    name=f"codgs-decode-{w}",
                    daemon=True,
                )
                proc.start()
                child.close()
                self.procs.append(proc)
                self.conns.append(parent)
                self.blocks.append(None)
                self.slot_bytes.append(0)
            self.infos = [None] * self.n
            for w, conn in enumerate(self.conns):
                status, payload, msgs, block = self._recv(conn)
                if block is not None:
                    self._attach(w, block)
                for m in msgs:
                    warnings.warn(m, stacklevel=4)
                if status == "error":
                    raise payload
                for c, info in payload.items():
                    self.infos[c] = info
        except BaseException:
            self.close()
            raise

    def _attach(self, w: int, block) -> None:
        name, slot_bytes = block
        shm = _Block(name=name)
        shm.close()  # the mapping is all that is needed
        try:
            shm.unlink()  # the name goes now; the memory stays while the worker (and views here) map it
        except FileNotFoundError:
            pass
        self.blocks[w], self.slot_bytes[w] = shm, int(slot_bytes)

    def _recv(self, conn):
        try:
            return conn.recv()
        except (EOFError, OSError) as e:
            raise RuntimeError(
                "a decode worker process died (see its output above); with backend='process' the main script "
                "must guard its code with `if __name__ == '__main__':` (workers are spawned, not forked)"
            ) from e

    def next_slot(self) -> int:
        """The slot the next submitted batch will overwrite (in every worker's block)."""
        return self.batches % 2

    def protect(self, queues) -> None:
        """Copy out the queued frames whose arrays are views of the slot the next batch overwrites (copy=False
        only: frames wait in the queues when some camera dropped a frame)."""
        if self.copy:
            return
        s = self.next_slot()
        slots = [
            np.ndarray((sb,), np.uint8, buffer=b.buf, offset=s * sb)
            for b, sb in zip(self.blocks, self.slot_bytes)
            if b is not None
        ]
        for q in queues:
            for i, fm in enumerate(q):
                if (
                    fm.num_blocks
                    and any(np.may_share_memory(fm.dst, v) for v in slots)
                    or (fm.image is not None and any(np.may_share_memory(fm.image, v) for v in slots))
                ):
                    q[i] = FrameMotion(
                        fm.index,
                        fm.kind,
                        fm.dst.copy(),
                        fm.src.copy(),
                        fm.size.copy(),
                        None if fm.image is None else fm.image.copy(),
                    )

    def submit(self):
        for conn in self.conns:
            conn.send("next")
        k = self.batches
        self.batches += 1
        return k

    def wait(self, batch):
        slot = batch % 2
        results = [None] * self.n
        for w, conn in enumerate(self.conns):
            status, out, msgs, grown = self._recv(conn)
            if grown is not None:
                self._attach(w, grown)
            for m in msgs:
                warnings.warn(m, stacklevel=4)
            sb = self.slot_bytes[w]
            used = max((h[2] + _camera_bytes(h[3], h[4]) for _, h, _, _, _ in out if h is not None), default=0)
            src = np.ndarray((sb,), np.uint8, buffer=self.blocks[w].buf, offset=slot * sb)[:used]
            if self.copy:
                data = np.empty(used, np.uint8)  # the one allocation of this worker's batch
                data[:] = src
            else:
                data = src
                data.flags.writeable = False
            for c, h, exc, t0, t1 in out:
                results[c] = (None if h is None else _frame_from_slot(data, h), exc, t0, t1)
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
        self.procs, self.conns, self.blocks = [], [], []  # a mapping goes with its last view (see _Block)


def _frame_from_slot(data: np.ndarray, head) -> FrameMotion:
    """A FrameMotion whose arrays are views of ``data`` (uint8, a slot or its copy) at the header's offset."""
    index, kind, off, m, shape = head
    arrays = []
    for dt in (np.float32, np.float32, np.int32):
        arrays.append(data[off : off + 8 * m].view(dt).reshape(m, 2))
        off += _aligned(8 * m)
    image = None
    if shape is not None:
        image = data[off : off + int(np.prod(shape))].reshape(shape)
    return FrameMotion(index, kind, arrays[0], arrays[1], arrays[2], image)


def _camera_names(paths: list[str], names, *, backend: str, threads, on_camera_end: str) -> list[str]:
    """The camera names of :class:`MultiViewReader` (default: the videos' file names without extension) once its
    arguments are known good; ``ValueError`` naming the bad one."""
    if on_camera_end not in ("error", "drop"):
        raise ValueError(f"on_camera_end must be 'error' or 'drop', got {on_camera_end!r}")
    if not paths:
        raise ValueError("MultiViewReader needs at least one video path")
    if names is None:
        names = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    names = [str(n) for n in names]
    if len(names) != len(paths):
        raise ValueError(f"MultiViewReader: {len(names)} names for {len(paths)} paths")
    if backend not in ("thread", "process"):
        raise ValueError(f"backend must be 'thread' or 'process', got {backend!r}")
    if threads is not None and (isinstance(threads, bool) or int(threads) < 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    return names


class MultiViewReader:
    """Iterate several cameras' videos in lockstep as :class:`MultiViewFrame`.

    paths:       one video per camera (low-delay H.264, see ``encode_video``).
    names:       camera names for messages (default: the file names without suffix).
    with_images: also decode the RGB images (``FrameMotion.image``).
    threads:     parallel decoders (threads or processes); None: min(cameras, CPU count).
    prefetch:    start decoding frame t+1 as soon as frame t is returned.
    backend:     "thread" or "process" (spawned workers; see the module doc).
    on_error:    per-camera handling of frames that do not decode ("warn" | "raise", see MotionVectorReader).
    skip_loop_filter: skip the decoders' deblocking filter (same motion vectors, altered pictures); None
                 (default): exactly when ``with_images`` is False (see MotionVectorReader).
    on_camera_end: "error" (default): a camera whose stream ends before the others' raises CameraMismatchError;
                 "drop": that camera drops out from the first frame it does not have (a cut or damaged file), with
                 one warning naming its file and the frame; it then gets an empty ``FrameMotion`` (no vectors, no
                 image) at every later frame, so the update goes on with the other cameras. :attr:`dropped` maps
                 each such camera's name to that frame. The stream ends when every camera has ended.
    copy:        "process" backend only. True (default): every frame's arrays are its own (one copy per worker
                 and frame out of the shared block). False: they are read-only views of the worker's shared
                 block, valid until the next frame is returned (``next()``/``read()``); use this when each
                 frame is consumed before the next is read (the stream loop), to allocate nothing per frame.

    Raises CameraMismatchError, naming the cameras, when their containers list different frame counts (at
    construction) or when, at some frame, cameras end early or disagree on I/P. A frame that some camera's
    reader skipped (it did not decode) is dropped from every camera with a warning naming the files that lack
    it: the frame indices then jump, and the cameras stay in step. Errors of one camera's decoder (they name its file)
    are raised in the caller's thread.
    Use as a context manager or call ``close()``.
    """

    def __init__(
        self,
        paths: Sequence,
        *,
        names: Sequence[str] | None = None,
        with_images: bool = False,
        threads: int | None = None,
        prefetch: bool = True,
        backend: Literal["thread", "process"] = "thread",
        on_error: Literal["warn", "raise"] = "warn",
        skip_loop_filter: bool | None = None,
        copy: bool = True,
        on_camera_end: Literal["error", "drop"] = "error",
    ):
        self.paths = [os.fspath(p) for p in paths]
        self.names = _camera_names(self.paths, names, backend=backend, threads=threads, on_camera_end=on_camera_end)
        self.on_camera_end = on_camera_end
        self.dropped: dict[str, int] = {}
        """Camera name -> the first frame it did not have (``on_camera_end="drop"``)."""
        self.backend_name = backend
        self.prefetch = bool(prefetch)
        self.threads = min(int(threads) if threads else (os.cpu_count() or 1), len(self.paths))
        self._backend = None
        self._pending = None
        self._done = False
        self._queues: list[list[FrameMotion]] = [[] for _ in self.paths]  # decoded, not yet handed out, per camera
        self._ended = [False] * len(self.paths)

        self.with_images = bool(with_images)
        self.skip_loop_filter = (not self.with_images) if skip_loop_filter is None else bool(skip_loop_filter)
        self.copy = bool(copy)
        cls = _ThreadBackend if backend == "thread" else _ProcessBackend
        self._backend = cls(self.paths, with_images, on_error, self.threads, self.skip_loop_filter, self.copy)
        try:
            counts = [i[0] for i in self._backend.infos]
            if None not in counts and len(set(counts)) > 1 and on_camera_end == "error":
                raise CameraMismatchError(
                    f"{self._odd_paths(counts)}: cameras disagree on frame count: "
                    f"{_group(self.names, [f'{c} frames' for c in counts])}"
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
            self._pending = self._submit()
        return frame

    def _submit(self):
        self._backend.protect(self._queues)  # queued frames that are views of the slot about to be rewritten
        return self._backend.submit()

    def _read_batch(self) -> None:
        """Decode one more frame of every camera into the per-camera queues (ended cameras read None)."""
        batch = self._pending if self._pending is not None else self._submit()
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
            live = [c for c, n in enumerate(self.names) if n not in self.dropped]
            if all(heads[c] is None for c in live):
                return None
            ended = [h is None for h in heads]
            if self.on_camera_end == "drop":
                self._drop_ended(heads, live)
                frame = self._aligned_live(heads, [c for c in live if self.names[c] not in self.dropped])
                if frame is None:
                    continue
                return frame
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
                warnings.warn(
                    f"{', '.join(lacking)}: frame {t} did not decode; dropped from cameras {', '.join(having)} "
                    "as well (the cameras must stay in step)",
                    stacklevel=3,
                )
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

    def _drop_ended(self, heads, live) -> None:
        """``on_camera_end="drop"``: the live cameras that ended while others go on drop out at the others' next
        frame."""
        going = [heads[c].index for c in live if heads[c] is not None]
        t = min(going)
        gone = [c for c in live if heads[c] is None]
        for c in gone:
            self.dropped[self.names[c]] = t
        if gone:
            left = len(live) - len(gone)
            warnings.warn(
                f"camera{'s' if len(gone) > 1 else ''} {', '.join(self.names[c] for c in gone)} "
                f"drop{'' if len(gone) > 1 else 's'} out of the update from frame {t}: no frame of "
                f"{', '.join(self.paths[c] for c in gone)} decodes from there (cut or damaged; {left} of "
                f"{len(self.names)} cameras go on)",
                stacklevel=4,
            )

    def _aligned_live(self, heads, live) -> MultiViewFrame | None:
        """The next frame of the live cameras (a frame some of them lack is dropped from all, warned), the dropped
        cameras filled in with empty motions; None when a frame was dropped and the queues must be read again."""
        indices = [heads[c].index for c in live]
        t = min(indices)
        if max(indices) != t:
            lacking = [self.paths[c] for c, i in zip(live, indices) if i != t]
            having = [self.names[c] for c, i in zip(live, indices) if i == t]
            warnings.warn(
                f"{', '.join(lacking)}: frame {t} did not decode; dropped from cameras {', '.join(having)} "
                "as well (the cameras must stay in step)",
                stacklevel=4,
            )
            for c, i in zip(live, indices):
                if i == t:
                    self._queues[c].pop(0)
            return None
        kinds = [heads[c].kind for c in live]
        if len(set(kinds)) > 1:
            raise CameraMismatchError(
                f"{', '.join(self.paths[c] for c in live)}: cameras disagree on the I/P pattern at frame {t}: "
                + _group([self.names[c] for c in live], [f"{k}-frame" for k in kinds])
            )
        fms = []
        for c in range(len(self.paths)):
            if c in live:
                fms.append(self._queues[c].pop(0))
            else:
                self._queues[c].clear()
                z = np.zeros((0, 2), np.float32)
                fms.append(FrameMotion(t, kinds[0], z, z.copy(), np.zeros((0, 2), np.int32), None))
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

    @property
    def backend(self):
        """The decoding backend in use (threads or spawned processes; None once closed): its ``readers`` (thread
        backend) or ``blocks``, ``slot_bytes`` and ``protect`` (process backend) are what the tests inspect."""
        return self._backend

    def wait_read_ahead(self) -> None:
        """Block until the read-ahead in flight (the next frame's decode, with ``prefetch``; thread backend, whose
        batch is one future per camera) has finished, without taking its frame."""
        if self._pending is not None:
            for fut in self._pending:
                fut.result()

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
        return (
            f"MultiViewReader({len(self.paths)} cameras, frames={self.num_frames}, "
            f"backend={self.backend_name!r}, threads={self.threads})"
        )
