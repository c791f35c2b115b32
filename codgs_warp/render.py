"""Transitional module: the rasterizer is :mod:`codgs_warp.rendering`; ``codgs_warp.render`` is the function
:func:`codgs_warp.rendering.render`.

This module exists only because ``codgs_warp.motion`` still imports ``Rasterizer`` from it (``from .render import
Rasterizer``); delete it when that import reads ``from .rendering import Rasterizer``. Importing a submodule binds the
package attribute of its name to the module, so while this module can be imported it forwards calls to the function:
``codgs_warp.render(gaussians, cameras, ...)`` keeps working after ``codgs_warp.motion`` has imported it. New code
imports :mod:`codgs_warp.rendering`.
"""

from __future__ import annotations

import sys
import types

from .rendering import Rasterizer, render

__all__ = ["Rasterizer"]


class _CallableModule(types.ModuleType):
    """This module, callable as the function :func:`codgs_warp.rendering.render` (see the module docstring)."""

    def __call__(self, *args, **kwargs):
        return render(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
