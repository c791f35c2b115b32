"""The per-frame host side of the update's inputs (codgs_warp/update_state.py): the codec blocks written per camera
straight into their host staging (``BlockBuffers.write``), the frame sizes in one copy (``StepCounters``) and the
decoded pictures copied once into theirs (``upload_pictures``), against NumPy twins of the code they replaced (the
blocks concatenated, then copied column by column; the pictures through a fresh host array). Every comparison is
exact (integers and float32 copies: tolerance 0). ``staged=True`` runs the CUDA path's host staging and copies on the
CPU device; ``staged=False`` is the CPU device's direct writes."""

import numpy as np
import pytest
import warp as wp

from codgs_warp.codec.motion_vectors import FrameMotion
from codgs_warp.update_state import BlockBuffers, PictureBuffers, StepCounters, upload_pictures


def reference_columns(motions, cameras: int, samples_per_axis: int):
    """The blocks as the update built them before: every camera's arrays concatenated, the first slots by a
    cumulative sum over the frame ((dst, src, size, cam, offset), total samples)."""
    if len(motions) != cameras:
        raise ValueError(f"got motion vectors for {len(motions)} cameras, the rig has {cameras}")
    dst, src, size, cam = [], [], [], []
    for c, m in enumerate(motions):
        md = np.asarray(m.dst, np.float32).reshape(-1, 2)
        dst.append(md)
        src.append(np.asarray(m.src, np.float32).reshape(-1, 2))
        size.append(np.asarray(m.size, np.int32).reshape(-1, 2))
        cam.append(np.full(md.shape[0], c, np.int32))
    dst, src, size, cam = (np.concatenate(x) for x in (dst, src, size, cam))
    spa = samples_per_axis
    per_block = (size[:, 0].astype(np.int64) * size[:, 1]) if spa == 0 else np.full(size.shape[0], spa * spa, np.int64)
    offsets = np.zeros(size.shape[0], np.int64)
    if size.shape[0]:
        offsets[1:] = np.cumsum(per_block)[:-1]
    return (dst, src, size, cam, offsets.astype(np.int32)), int(per_block.sum())


def reference_pictures(images, shape):
    """The pictures as the upload wrote them before: a fresh [C, H, W, 3] array, zero where a camera has none."""
    out = np.empty(shape, np.uint8)
    for c, im in enumerate(images):
        out[c] = 0 if im is None else np.asarray(im)
    return out


def random_motions(rng, counts, dtype=np.float32, ended=()):
    """One FrameMotion per camera with ``counts[c]`` blocks of mixed partition sizes (4..16 px); the cameras in
    ``ended`` carry what the reader gives a camera whose stream ended (no vectors, no image)."""
    out = []
    for c, m in enumerate(counts):
        if c in ended:
            z = np.zeros((0, 2), np.float32)
            out.append(FrameMotion(3, "P", z, z.copy(), np.zeros((0, 2), np.int32), None))
            continue
        dst = (rng.random((m, 2)) * 640).astype(dtype)
        src = (dst + rng.normal(0, 3, (m, 2))).astype(dtype)
        size = rng.choice([4, 8, 16], size=(m, 2)).astype(np.int32)
        out.append(FrameMotion(3, "P", dst, src, size, None))
    return out


def device_columns(blocks: BlockBuffers, B: int):
    """The five columns' first ``B`` rows as the device holds them."""
    return (
        blocks.dst.numpy()[:B],
        blocks.src.numpy()[:B],
        blocks.size.numpy()[:B],
        blocks.cam.numpy()[:B],
        blocks.offset.numpy()[:B],
    )


@pytest.mark.parametrize("staged", [True, False])
@pytest.mark.parametrize("spa", [1, 2, 4, 0])
def test_blocks_written_per_camera_equal_the_concatenation(staged, spa):
    rng = np.random.default_rng(spa)
    counts = [int(x) for x in rng.integers(0, 300, 27)]
    counts[3] = 0  # a camera with no block (all intra, or skipped)
    motions = random_motions(rng, counts, ended=(7,))
    blocks = BlockBuffers(wp.get_device("cpu"), wp.zeros(1, dtype=wp.int32), staged=staged)
    for frame in range(3):  # the second and third frames reuse (and the third outgrows) the buffers
        if frame == 2:
            motions = random_motions(rng, [c + 400 for c in counts], dtype=np.float64)  # cast on the way in
        ref, total = reference_columns(motions, 27, spa)
        B, got_total = blocks.write(motions, 27, spa)
        assert (B, got_total) == (ref[0].shape[0], total)
        for got, want in zip(device_columns(blocks, B), ref):
            assert got.dtype == want.dtype or got.dtype.kind == want.dtype.kind
            np.testing.assert_array_equal(got.reshape(want.shape), want)
    assert blocks.capacity >= B and blocks.capacity & (blocks.capacity - 1) == 0


def test_blocks_staged_take_one_copy_per_frame(monkeypatch):
    copies = []
    real = wp.copy

    def counted(dest, src, *a, **k):
        copies.append(dest.size)
        return real(dest, src, *a, **k)

    monkeypatch.setattr(wp, "copy", counted)
    rng = np.random.default_rng(0)
    blocks = BlockBuffers(wp.get_device("cpu"), wp.zeros(1, dtype=wp.int32), staged=True)
    blocks.write(random_motions(rng, [900] * 27), 27, 2)
    assert copies == [8 * blocks.capacity]
    copies.clear()
    assert blocks.write(random_motions(rng, [0] * 27), 27, 2) == (0, 0)  # nothing to copy
    assert copies == []


def test_blocks_errors_name_the_camera():
    rng = np.random.default_rng(1)
    blocks = BlockBuffers(wp.get_device("cpu"), wp.zeros(1, dtype=wp.int32), staged=True)
    motions = random_motions(rng, [5, 6, 7])
    with pytest.raises(ValueError, match="got motion vectors for 3 cameras, the rig has 4"):
        blocks.write(motions, 4, 2)
    bad = list(motions)
    bad[2] = FrameMotion(3, "P", motions[2].dst, motions[2].src[:3], motions[2].size, None)
    with pytest.raises(ValueError, match="camera 2: dst .* must all be"):
        blocks.write(bad, 3, 2)
    bad = list(motions)
    size = motions[1].size.copy()
    size[0, 1] = 0
    bad[1] = FrameMotion(3, "P", motions[1].dst, motions[1].src, size, None)
    with pytest.raises(ValueError, match="camera 1: block sizes must be positive"):
        blocks.write(bad, 3, 2)


def test_blocks_beyond_the_int32_slots_raise():
    size = np.full((1, 2), 2**16, np.int32)
    big = [FrameMotion(3, "P", np.zeros((1, 2), np.float32), np.zeros((1, 2), np.float32), size, None)] * 2
    blocks = BlockBuffers(wp.get_device("cpu"), wp.zeros(1, dtype=wp.int32), staged=False)
    with pytest.raises(ValueError, match="exceed the int32 slot range"):
        blocks.write(big, 2, 0)


@pytest.mark.parametrize("staged", [True, False])
def test_frame_sizes_in_one_copy(staged, monkeypatch):
    copies = []
    real = wp.copy
    monkeypatch.setattr(wp, "copy", lambda d, s, *a, **k: (copies.append(1), real(d, s, *a, **k)))
    counters = StepCounters(wp.get_device("cpu"), staged=staged)
    assert counters.frame.numpy().tolist() == [0, 0] and counters.params.numpy().tolist() == [1.0]
    counters.upload(27022, 108088, 4.0)
    assert counters.frame.numpy().tolist() == [27022, 108088]
    assert counters.num_blocks.numpy().tolist() == [27022] and counters.num_samples.numpy().tolist() == [108088]
    assert counters.params.numpy().tolist() == [4.0]
    assert len(copies) == (1 if staged else 0)


def pictures_of(rng, C, H, W, missing=()):
    return [None if c in missing else rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in range(C)]


@pytest.mark.parametrize("staged", [True, False])
def test_pictures_equal_the_fresh_array_upload(staged):
    rng = np.random.default_rng(2)
    C, H, W = 5, 12, 20
    buf = PictureBuffers(C, H, W, wp.get_device("cpu"), staged=staged)
    assert (buf.img_host is not None) == staged
    for missing in ((), (1,), (0, 4)):  # every camera; one whose stream ended; two without a picture
        images = pictures_of(rng, C, H, W, missing)
        if missing:
            images[2] = images[2][::-1].copy()  # a copy of its own, not a view of the others'
        ok = buf.upload(images, "test")
        np.testing.assert_array_equal(buf.img.numpy(), reference_pictures(images, (C, H, W, 3)))
        assert ok.tolist() == [c not in missing for c in range(C)]
        assert buf.camera_ok.numpy().tolist() == [int(c not in missing) for c in range(C)]
    # a frame where no camera has a picture writes nothing: the device keeps the last pictures
    before = buf.img.numpy().copy()
    assert not buf.upload([None] * C, "test").any()
    np.testing.assert_array_equal(buf.img.numpy(), before)


def test_pictures_from_shared_slot_views():
    # the process decoder's pictures are read-only views of one shared slot per worker: copied once, unchanged
    rng = np.random.default_rng(3)
    C, H, W = 4, 8, 10
    slot = rng.integers(0, 256, C * H * W * 3 + 64, dtype=np.uint8)
    slot.flags.writeable = False
    images = [slot[16 + c * H * W * 3 : 16 + (c + 1) * H * W * 3].reshape(H, W, 3) for c in range(C)]
    device_img = wp.zeros((C, H, W, 3), dtype=wp.uint8, device="cpu")
    host_img = wp.zeros((C, H, W, 3), dtype=wp.uint8, device="cpu")
    assert upload_pictures(images, device_img, host_img, "test").tolist() == [1] * C
    np.testing.assert_array_equal(device_img.numpy(), reference_pictures(images, (C, H, W, 3)))


@pytest.mark.parametrize("staged", [True, False])
def test_picture_errors_name_the_camera_and_write_nothing(staged):
    rng = np.random.default_rng(4)
    C, H, W = 3, 6, 8
    buf = PictureBuffers(C, H, W, wp.get_device("cpu"), staged=staged)
    with pytest.raises(ValueError, match="test: got 2 pictures, the train rig has 3 cameras"):
        buf.upload(pictures_of(rng, 2, H, W), "test")
    images = pictures_of(rng, C, H, W)
    images[1] = images[1][:, :5]
    with pytest.raises(ValueError, match=r"test: camera 1's picture has shape \(6, 5, 3\)"):
        buf.upload(images, "test")
    assert not buf.img.numpy().any() and buf.uploads == 0
    if staged:
        assert not buf.img_host.numpy().any()


def test_camera_masks_are_copied_only_when_they_change(monkeypatch):
    # PictureBuffers.camera_ok and DecodedLuminance.camera_ok hold, after every frame, what a copy per frame gave
    # (the camera had a picture; for the luminance: in frames t and t-1), with a copy only where the mask changed
    from codgs_warp.update_state import DecodedLuminance

    rng = np.random.default_rng(5)
    C, H, W = 4, 6, 8
    assigns = []
    real = wp.array.assign
    monkeypatch.setattr(wp.array, "assign", lambda self, src: (assigns.append(self.shape), real(self, src))[1])
    buf = PictureBuffers(C, H, W, wp.get_device("cpu"), staged=True)
    lum = DecodedLuminance("cpu")
    prev = None
    for missing in ((), (), (2,), (2,), (), (0, 1, 2, 3), ()):
        assigns.clear()
        buf.upload(pictures_of(rng, C, H, W, missing), "test")
        had = np.array([c not in missing for c in range(C)])
        assert buf.camera_ok.numpy().tolist() == had.astype(int).tolist()
        lum.load(buf, has_pictures=had.any())
        both = had & prev if prev is not None else np.zeros(C, bool)
        assert lum.camera_ok.numpy().tolist() == both.astype(int).tolist()
        lum.advance()
        prev = had
        assert len(assigns) <= 2
    lum.load(buf)  # the last frame had every picture, and so does this one: both masks all ones
    lum.advance()
    assigns.clear()
    buf.upload(pictures_of(rng, C, H, W), "test")
    lum.load(buf)
    assert assigns == []  # as in the frame before: nothing to copy
    assert buf.camera_ok.numpy().all() and lum.camera_ok.numpy().all()


def test_each_device_default_path(device):
    # the default for the device: on CUDA the pinned staging and one copy each (the path the card runs), on the CPU
    # device direct writes; blocks, frame sizes and pictures as the references have them
    rng = np.random.default_rng(6)
    d = wp.get_device(device)
    motions = random_motions(rng, [int(x) for x in rng.integers(0, 200, 6)], ended=(2,))
    blocks = BlockBuffers(d, wp.zeros(1, dtype=wp.int32, device=d))
    assert blocks.staged == d.is_cuda
    ref, total = reference_columns(motions, 6, 2)
    B, got_total = blocks.write(motions, 6, 2)
    assert (B, got_total) == (ref[0].shape[0], total)
    for got, want in zip(device_columns(blocks, B), ref):
        np.testing.assert_array_equal(got.reshape(want.shape), want)
    counters = StepCounters(d)
    counters.upload(B, total, 4.0)
    assert counters.frame.numpy().tolist() == [B, total] and counters.params.numpy().tolist() == [4.0]
    buf = PictureBuffers(6, 10, 14, d)
    images = pictures_of(rng, 6, 10, 14, missing=(2,))
    assert buf.upload(images, "test").tolist() == [c != 2 for c in range(6)]
    np.testing.assert_array_equal(buf.img.numpy(), reference_pictures(images, (6, 10, 14, 3)))
    assert buf.camera_ok.numpy().tolist() == [int(c != 2) for c in range(6)]
    if d.is_cuda:
        with pytest.raises(ValueError, match="needs a host staging"):
            BlockBuffers(d, wp.zeros(1, dtype=wp.int32, device=d), staged=False).grow(1)
