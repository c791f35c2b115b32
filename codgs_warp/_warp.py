"""Warp initialisation and device helpers shared by the orchestration modules."""

from __future__ import annotations

import importlib
import os
import pkgutil

import warp as wp

from . import kernels

_initialised = False


def init() -> None:
    """Initialise Warp once, quietly (set CODGS_WARP_VERBOSE=1 to see the banner and kernel compilation).

    ``CODGS_WARP_CUDA_OUTPUT=cubin`` makes Warp build (and look up) CUDA modules as cubins for the card's own
    architecture instead of PTX, which is what ``benchmarks/precompile.py`` writes on a machine without a GPU; left
    unset, Warp chooses (PTX where the driver is at least as new as Warp's compiler)."""
    global _initialised
    if not _initialised:
        if os.environ.get("CODGS_WARP_VERBOSE", "0") != "1":
            wp.config.log_level = wp.LOG_WARNING  # no start-up banner or per-module load lines
        cuda_output = os.environ.get("CODGS_WARP_CUDA_OUTPUT")
        if cuda_output:
            if cuda_output not in ("cubin", "ptx"):
                raise ValueError(f"CODGS_WARP_CUDA_OUTPUT={cuda_output!r}: expected 'cubin' or 'ptx'")
            wp.config.cuda_output = cuda_output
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
    returns their names. A launch then never pays for compilation or loading: call it before timing anything.

    On a CUDA device the modules compile in parallel (one thread per core); on the CPU one after the other."""
    init()
    names = [f"{kernels.__name__}.{info.name}" for info in pkgutil.iter_modules(kernels.__path__)]
    mods = [importlib.import_module(n) for n in names]
    dev = wp.get_device(device)
    if dev.is_cuda:
        # one NVRTC compilation per module, independent of each other: in parallel on a cold cache (a fresh GPU
        # machine spent minutes compiling them one after the other)
        wp.force_load(device=dev, modules=[wp.get_module(m.__name__) for m in mods], max_workers=os.cpu_count() or 1)
    else:
        for mod in mods:
            wp.load_module(mod, device=dev)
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
