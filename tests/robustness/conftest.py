"""Fixtures of the robustness suite: one tiny synthetic dataset written once per session, copied per case, and
helpers to run ``codgs-warp`` in a subprocess and check the rule of issue 7 (a clear one-line error naming the file,
or a skipped frame with a warning; never a traceback, a hang, a crash or NaN)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

TINY_FRAMES = 12
TINY_GOP = 8
CLI_TIMEOUT = 180  # s: a cold Warp kernel cache on 2 CPU cores compiles the kernels first


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """The tiny synthetic scene, 12 frames, I-frames at 0 and 8, seed 0 (written once; never modify it)."""
    from codgs_warp.synth import write_dataset

    root = tmp_path_factory.mktemp("robustness") / "tiny"
    write_dataset(root, preset="tiny", frames=TINY_FRAMES, gop=TINY_GOP, seed=0, device="cpu", progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_cameras(tiny_dataset) -> list[str]:
    """Names of the train cameras of the tiny dataset (rig order)."""
    from codgs_warp.io import open_dataset

    return list(open_dataset(tiny_dataset).train.names)


@pytest.fixture
def dataset_copy(tmp_path, tiny_dataset):
    """A function () -> Path: a fresh copy of the tiny dataset to damage."""

    def make(name: str = "ds") -> Path:
        dst = tmp_path / name
        shutil.copytree(tiny_dataset, dst, ignore=shutil.ignore_patterns(".codgs_cache"))
        return dst

    return make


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
    assert proc.returncode == 2, f"exit {proc.returncode} (a crash or an unhandled error?)\nstderr:\n{proc.stderr[-3000:]}"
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
