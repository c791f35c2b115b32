"""``codgs-warp run`` stopped from outside mid-stream (Ctrl-C, SIGTERM from a job scheduler or ``timeout``): no
traceback, every file it wrote complete, and the metrics of the frames already streamed kept."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from robustness_cli import assert_finite_gaussians, cli_env

from codgs_warp.gaussians import Gaussians

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


def _run_and_signal(dataset, out, sig):
    """Start a run with --save-gaussians, send ``sig`` once the third PLY exists; (returncode, stderr)."""
    cmd = [
        sys.executable,
        "-m",
        "codgs_warp",
        "run",
        str(dataset),
        "--device",
        "cpu",
        "--out",
        str(out),
        "--no-video",
        "--baselines",
        "none",
        "--save-gaussians",
    ]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=cli_env())
    try:
        t0 = time.monotonic()
        while not (out / "gaussians" / "000002.ply").exists():
            if p.poll() is not None or time.monotonic() - t0 > 180:
                pytest.fail(f"run ended or stalled before frame 2 (rc {p.returncode})")
            time.sleep(0.01)
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail(f"hang after signal {sig}")
    if p.returncode == 0:
        pytest.skip("the run finished before the signal arrived")
    return p.returncode, err


def _check_plys(out):
    plys = sorted((out / "gaussians").iterdir())
    assert plys and not [p for p in plys if not p.name.endswith(".ply")], plys  # no temporary file left
    for p in plys:
        assert_finite_gaussians(Gaussians.load_ply(p, device="cpu"), p.name)
    return len(plys)


def test_sigint_keeps_outputs(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    rc, err = _run_and_signal(tiny_dataset, out, signal.SIGINT)
    assert rc == 130 and "codgs-warp: interrupted" in err and "Traceback" not in err, err[-3000:]
    n = _check_plys(out)
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["frames"] >= 3 and n >= 3


def test_sigterm_leaves_complete_files(tiny_dataset, tmp_path):
    """A SIGTERM kills the process; what it wrote (atomic renames) is complete."""
    out = tmp_path / "out"
    _run_and_signal(tiny_dataset, out, signal.SIGTERM)
    _check_plys(out)
    if (out / "metrics.json").exists():
        json.loads((out / "metrics.json").read_text())
    assert not [f for f in os.listdir(out) if ".tmp" in f]


def test_sigterm_keeps_metrics(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    # SIGTERM is handled like Ctrl-C (codgs_warp/cli/__init__.py): the frames already streamed keep their metrics
    rc, err = _run_and_signal(tiny_dataset, out, signal.SIGTERM)
    assert "Traceback" not in err
    assert rc == 143, (rc, err)
    m = json.loads((out / "metrics.json").read_text())
    assert m["complete"] is False and m["frames"] >= 3
