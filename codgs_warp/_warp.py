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
    """Resolve ``device`` (None: CUDA if present, else CPU) to a ``wp.context.Device``.

    A device that does not exist raises ``ValueError`` naming the devices there are (and, for a CUDA device on a
    machine without one, that no CUDA device was found)."""
    init()
    if device is None:
        return wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    if isinstance(device, str):
        have = [d.alias for d in wp.get_devices()]
        if device not in have and device != "cuda":
            if device.startswith("cuda") and not wp.is_cuda_available():
                raise ValueError(
                    f"device {device!r}: no CUDA device was found (no NVIDIA driver or GPU visible to Warp); devices "
                    f"here: {', '.join(have)} (use --device cpu)"
                )
            raise ValueError(f"device {device!r}: no such device; devices here: {', '.join(have)}")
        if device == "cuda" and not wp.is_cuda_available():
            raise ValueError(
                "device 'cuda': no CUDA device was found (no NVIDIA driver or GPU visible to Warp); devices here: "
                f"{', '.join(have)}"
            )
    return wp.get_device(device)


def load_kernels(device) -> list[str]:
    """Load (on a first run: compile, then cache on disk) every Warp module of ``codgs_warp.kernels`` on ``device``;
    returns their names. A launch then never pays for compilation or loading: call it before timing anything."""
    import importlib
    import pkgutil

    from . import kernels

    init()
    names = []
    for info in pkgutil.iter_modules(kernels.__path__):
        mod = importlib.import_module(f"{kernels.__name__}.{info.name}")
        wp.load_module(mod, device=device)
        names.append(mod.__name__)
    return names


def kernel_cache_dir() -> str | None:
    """The folder where Warp keeps the compiled kernels (``warp.config.kernel_cache_dir``: ``$WARP_CACHE_PATH``, else
    the user cache, ``~/.cache/warp/<version>`` on Linux), or None before it is known."""
    init()
    return wp.config.kernel_cache_dir


def kernel_cache_entries() -> set[str]:
    """The names in :func:`kernel_cache_dir` (one ``wp_<module>_<hash>`` entry per compiled module and device)."""
    d = kernel_cache_dir()
    try:
        return set(os.listdir(d)) if d else set()
    except OSError:
        return set()
