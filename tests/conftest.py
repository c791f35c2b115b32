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


@pytest.fixture(params=DEVICES)
def device(request):
    """A Warp device name: 'cpu' always, 'cuda:0' when present."""
    return request.param


@pytest.fixture
def rng(request):
    """A fresh random generator per test, seeded from the test id so that a failure reproduces."""
    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)
