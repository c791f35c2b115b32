"""Shared fixtures: every device test runs on the CPU device, and on CUDA when one is present."""

from __future__ import annotations

import os
import zlib

import numpy as np
import pytest
import warp as wp

os.environ.setdefault("MPLBACKEND", "Agg")
wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(scope="session", autouse=True)
def _user_cache(tmp_path_factory):
    """Encoded streams and synthetic scenes go to the user cache: a folder of this test session unless
    CODGS_WARP_CACHE names one (the tests never write into the home folder's cache)."""
    if os.environ.get("CODGS_WARP_CACHE"):
        yield os.environ["CODGS_WARP_CACHE"]
        return
    path = str(tmp_path_factory.mktemp("user_cache"))
    os.environ["CODGS_WARP_CACHE"] = path
    try:
        yield path
    finally:
        os.environ.pop("CODGS_WARP_CACHE", None)


@pytest.fixture(params=DEVICES)
def device(request):
    """A Warp device name: 'cpu' always, 'cuda:0' when present."""
    return request.param


@pytest.fixture
def rng(request):
    """A fresh random generator per test, seeded from the test id so that a failure reproduces."""
    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)
