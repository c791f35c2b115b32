"""Helpers of the robustness suite: run ``codgs-warp`` in a subprocess under a timeout and check the rule of issue 7
(a clear one-line error naming the file, or a skipped frame with a warning; never a traceback, a hang, a crash or
NaN). A module of its own (not conftest) so that the test modules import it by a unique name."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
CLI_TIMEOUT = 180  # s: a cold Warp kernel cache on 2 CPU cores compiles the kernels first


def cli_env() -> dict:
    env = dict(os.environ)
    env.pop("CODGS_WARP_DEBUG", None)
    env["CUDA_VISIBLE_DEVICES"] = ""
    env["CODGS_WARP_DEVICE"] = "cpu"
    env["MPLBACKEND"] = "Agg"
    env["PYTHONFAULTHANDLER"] = "1"
    return env


def run_cli(*args, timeout: float = CLI_TIMEOUT, cwd=None) -> subprocess.CompletedProcess:
    """``python -m codgs_warp ARGS`` with a timeout (a hang fails the test, it does not stall the suite)."""
    cmd = [sys.executable, "-m", "codgs_warp", *map(str, args)]
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=cli_env(), cwd=cwd)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"hang: {' '.join(cmd)} ran past {timeout} s\nstderr tail: {(e.stderr or b'')[-2000:]!r}")


def run_stream(dataset, out, *extra, frames=None, timeout: float = CLI_TIMEOUT) -> subprocess.CompletedProcess:
    """``codgs-warp run DATASET --device cpu --out OUT --no-video --baselines none`` (the cheapest full run)."""
    args = ["run", dataset, "--device", "cpu", "--out", out, "--no-video", "--baselines", "none", *extra]
    if frames is not None:
        args += ["--frames", frames]
    return run_cli(*args, timeout=timeout)


def error_lines(proc) -> list[str]:
    return [ln for ln in proc.stderr.splitlines() if ln.startswith("codgs-warp: error:")]


def assert_clean_error(proc, *needles: str) -> str:
    """The rule for an input that cannot be used: exit code 2, exactly one ``codgs-warp: error:`` line that
    names each of ``needles`` (file names, keys), no traceback, no crash signal. Returns the error line."""
    assert proc.returncode > 0, f"expected an error, got exit {proc.returncode}\nstderr:\n{proc.stderr[-3000:]}"
    assert proc.returncode == 2, (
        f"exit {proc.returncode} (a crash or an unhandled error?)\nstderr:\n{proc.stderr[-3000:]}"
    )
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "Fatal Python error" not in proc.stderr, proc.stderr[-3000:]
    lines = error_lines(proc)
    assert len(lines) == 1, f"want one error line, got {lines}\nstderr:\n{proc.stderr[-3000:]}"
    for n in needles:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


def assert_ok_or_clean_error(proc, *needles: str) -> str:
    """Exit 0, or the clean error of :func:`assert_clean_error`. Returns 'ok' or the error line."""
    if proc.returncode == 0:
        assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
        return "ok"
    return assert_clean_error(proc, *needles)


def assert_finite_gaussians(g, where: str = "") -> None:
    """No NaN/Inf in the means and quaternions; quaternions unit within 1e-5."""
    means, quats = g.means_numpy(), g.quats_numpy()
    assert np.isfinite(means).all(), f"{where}: NaN/Inf in the means"
    assert np.isfinite(quats).all(), f"{where}: NaN/Inf in the quaternions"
    assert np.abs(np.linalg.norm(quats.astype(np.float64), axis=1) - 1.0).max() < 1e-5, f"{where}: quaternions not unit"
