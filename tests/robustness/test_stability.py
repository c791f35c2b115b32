"""Long-run stability (longrun.py at a tiny size) and determinism (two runs of the same stream)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from robustness_cli import HERE, cli_env

DETERMINISM_TOL_M = 1e-6
"""Two runs of the same stream on the CPU device must agree to 1 micrometre (measured: bit-identical; the CPU
device runs each kernel on one thread, so the float atomics add in the same order). On CUDA the atomics reorder
the float64 voxel sums; longrun.py / the lead's GPU run report that difference."""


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
    assert dm <= DETERMINISM_TOL_M and dq <= DETERMINISM_TOL_M
    moved = float(np.abs(a[7][1].astype(np.float64) - a[0][1]).max())
    assert moved > 1e-3, "the stream moved nothing: the comparison would be vacuous"


def test_longrun_script_tiny(tmp_path):
    """longrun.py (the lead runs it as --preset panoptic-like --frames 300 --device cuda:0) at a tiny size:
    one 24-frame GOP, checks every 4 frames; --check fails it on a non-unit quaternion, NaN/Inf or growing
    Warp allocations."""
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
    assert s["determinism"]["frames"] == 6 and s["determinism"]["max_abs_means_m"] <= DETERMINISM_TOL_M
