"""Warp initialisation and device helpers shared by the orchestration modules."""

from __future__ import annotations

import os

import warp as wp

_initialised = False


def init() -> None:
    """Initialise Warp once, quietly (set CODGS_WARP_VERBOSE=1 to see the banner and kernel compilation)."""
    global _initialised
    if not _initialised:
        if os.environ.get("CODGS_WARP_VERBOSE", "0") != "1":
            wp.config.log_level = wp.LOG_WARNING  # no start-up banner or per-module load lines
        wp.init()
        _initialised = True


def get_device(device=None):
    """Resolve ``device`` (None: CUDA if present, else CPU) to a ``wp.context.Device``."""
    init()
    if device is None:
        return wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    return wp.get_device(device)
