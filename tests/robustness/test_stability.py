"""Long-run stability (longrun.py at a tiny size) and determinism (two runs of the same stream)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from robustness_cli import HERE, cli_env

"""Two runs of the same stream must give the same Gaussians bit for bit: the sums whose order an atomic would change
are fixed point (kernels/fixed_point.py; tests/test_determinism.py permutes the inputs on the CPU device, where a
launch runs its threads in one order). On CUDA, ``longrun.py --check`` (benchmarks/gpu.sh ``determinism``) fails when
two streams differ."""


def _stream_states(dataset, preset):
    from codgs_warp.stream import StreamController

    ctl = StreamController(dataset, preset, device="cpu", baselines=(), evaluate=False)
    out = []
    for fr in ctl.stream():
        g = ctl.gaussians
        out.append((fr.index, g.means_numpy().copy(), g.quats_numpy().copy(), fr.methods["codec"].skipped))
    return out


@pytest.mark.parametrize("preset", ["light", "medium"])
def test_two_runs_give_the_same_gaussians(tiny_dataset, preset):
    a = _stream_states(tiny_dataset, preset)
    b = _stream_states(tiny_dataset, preset)
    assert [x[0] for x in a] == [x[0] for x in b] == list(range(12))
    dm = max(float(np.abs(x[1].astype(np.float64) - y[1]).max()) for x, y in zip(a, b))
    dq = max(float(np.abs(x[2].astype(np.float64) - y[2]).max()) for x, y in zip(a, b))
    print(f"determinism {preset}: max |means a - b| = {dm:.3g} m, max |quats a - b| = {dq:.3g}")
    assert all(x[1].tobytes() == y[1].tobytes() and x[2].tobytes() == y[2].tobytes() for x, y in zip(a, b)), (dm, dq)
    moved = float(np.abs(a[7][1].astype(np.float64) - a[0][1]).max())
    assert moved > 1e-3, "the stream moved nothing: the comparison would be vacuous"


def test_longrun_script_tiny(tmp_path):
    """longrun.py (the lead runs it as --preset panoptic-like --frames 300 --device cuda:0) at a tiny size:
    one 24-frame GOP, checks every 4 frames; --check fails it on a non-unit quaternion, NaN/Inf, growing Warp
    allocations or two streams of the first 6 frames that differ in any bit."""
    out = tmp_path / "longrun.json"
    cmd = [
        sys.executable,
        str(HERE / "longrun.py"),
        "--preset",
        "tiny",
        "--frames",
        "24",
        "--every",
        "4",
        "--device",
        "cpu",
        "--json",
        str(out),
        "--check",
        "--quiet",
        "--determinism-frames",
        "6",
        "--workdir",
        str(tmp_path / "work"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=cli_env())
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    s = r["summary"]
    assert r["frames"] == 24 and s["frames_streamed"] == 24 and s["i_frames"] == 1 and s["p_frames"] == 23
    assert s["max_quat_norm_dev"] < 1e-5
    assert s["nonfinite_max"] == 0
    assert (
        s["static_mm_final"] is not None and s["static_mm_final"] < 20.0
    )  # mm; the 1000-frame figure is in docs/robustness.md
    assert s["warp_growth_mb_per_100"] is not None and s["warp_growth_mb_per_100"] < 1.0
    assert len(r["series"]["frame"]) == 7 and r["series"]["frame"][-1] == 23
    assert s["determinism"]["frames"] == 6 and s["determinism"]["bit_identical"]
    assert s["determinism"]["differing_gaussians"] == 0 and s["determinism"]["max_abs_means_m"] == 0.0
    assert "determinism: the first 6 frames streamed twice: bit-identical" in proc.stdout


def test_longrun_check_fails_on_gaussians_that_differ_in_one_bit():
    """The determinism check of longrun.py --check (the comparison and the line it prints), on hand-built states: one
    bit of one Gaussian's quaternion flipped fails it, the same arrays (NaN included, same bits) pass."""
    import longrun

    rng = np.random.default_rng(0)
    means = rng.normal(size=(50, 3)).astype(np.float32)
    quats = rng.normal(size=(50, 4)).astype(np.float32)
    means[3, 1] = np.nan
    same = longrun.compare_gaussians((means, quats), (means.copy(), quats.copy()))
    assert same["bit_identical"] and same["differing_gaussians"] == 0
    flipped = quats.copy()
    flipped.view(np.uint32)[7, 2] ^= 1  # the last bit of one component
    det = longrun.compare_gaussians((means, quats), (means, flipped))
    assert not det["bit_identical"] and det["differing_gaussians"] == 1 and 0 < det["max_abs_quats"] < 1e-6
    ok = {"max_quat_norm_dev": 0.0, "nonfinite_max": 0, "frames_streamed": 2, "warp_growth_mb_per_100": 0.0}
    assert longrun.check({"frames": 2, "summary": {**ok, "determinism": {**same, "frames": 2}}}) == []
    (msg,) = longrun.check({"frames": 2, "summary": {**ok, "determinism": {**det, "frames": 2}}})
    assert msg.startswith("not deterministic: the first 2 frames streamed twice") and "1 differ" in msg
