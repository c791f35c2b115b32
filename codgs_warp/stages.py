"""The stages of a streamed frame: one registry of their names and roles, read by the stream, the bench, the plots
and the viewer.

Every timer the stream records per frame and method (milliseconds, in ``MethodFrame.ms`` and ``metrics.json``
``methods[name].ms``) is a :class:`Stage` of :data:`STAGE_REGISTRY`, in pipeline order. A stage's flags say what it
takes part in:

* ``update`` — timed by :class:`codgs_warp.motion.MotionUpdater` itself (its ``stage_ms``, device-synchronised);
* ``end_to_end`` — summed into ``end_to_end``: the latency of a frame when decode, update and render run one after the
  other (the paper's unified protocol);
* ``required`` — always present in ``metrics.json`` (0 where it did not run), so that readers can rely on the key;
* ``p_frame`` — can take time on a P-frame (the bench's table has one column each for those that are summed).

The tuples below are derived from the registry; use them rather than spelling stage names out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

__all__ = [
    "Stage",
    "STAGE_REGISTRY",
    "STAGES",
    "UPDATE_STAGES",
    "END_TO_END_STAGES",
    "REQUIRED_STAGES",
    "P_FRAME_STAGES",
    "StageTimer",
]


@dataclass(frozen=True)
class Stage:
    """One per-frame timer: its ``name`` (the ``ms`` key), what it measures (``doc``) and its roles (module
    docstring)."""

    name: str
    doc: str
    update: bool = False
    end_to_end: bool = False
    required: bool = False
    p_frame: bool = True


STAGE_REGISTRY: tuple[Stage, ...] = (
    Stage(
        "decode",
        "wall time of the multi-camera decode of the frame (with the flow baseline, the conversion to RGB too)",
        end_to_end=True,
        required=True,
    ),
    Stage(
        "decode_wait",
        "how long the codec path blocked for the prefetched decode (hidden behind the previous frame otherwise)",
    ),
    Stage(
        "flow", "the optical-flow baseline's dense flow between frames t and t-1 of every train camera", end_to_end=True
    ),
    Stage("keyframe", "loading an I-frame's keyframe and resetting every method to it", end_to_end=True, p_frame=False),
    Stage(
        "depth", "expected-depth render of G(t-1) for the train cameras", update=True, end_to_end=True, required=True
    ),
    Stage("lift", "motion-vector samples lifted to 3D correspondences", update=True, end_to_end=True, required=True),
    Stage(
        "voxels",
        "correspondences hashed into sparse voxels and their moments accumulated, every scale",
        update=True,
        end_to_end=True,
        required=True,
    ),
    Stage(
        "kabsch",
        "the rigid fit of every occupied voxel (Kabsch or ray-projected), its residual and inlier ratio",
        update=True,
        end_to_end=True,
        required=True,
    ),
    Stage(
        "update",
        "scale selection and the rigid update of every Gaussian (the oracle: uploading the true state)",
        update=True,
        end_to_end=True,
        required=True,
    ),
    Stage(
        "photo",
        "the photometric refinement against the decoded train pictures (UpdateConfig.photo_iterations), its depth "
        "render included",
        update=True,
        end_to_end=True,
    ),
    Stage("render", "rendering the held-out (test) views, device-synchronised", end_to_end=True, required=True),
    Stage("end_to_end", "the sum of the end_to_end stages", required=True),
    Stage("loop", "the codec path's wall time on the frame, the wait for the prefetched decode included"),
)
"""Every per-frame timer, in pipeline order."""

STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_REGISTRY)
"""Every stage name, in pipeline order."""

UPDATE_STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_REGISTRY if s.update)
"""The stages :class:`~codgs_warp.motion.MotionUpdater` times (``stage_ms`` keys)."""

END_TO_END_STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_REGISTRY if s.end_to_end)
"""The stages ``end_to_end`` sums, in pipeline order (the order of the sum)."""

REQUIRED_STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_REGISTRY if s.required)
"""The stages every method's ``ms`` in ``metrics.json`` holds (0 where not run)."""

P_FRAME_STAGES: tuple[str, ...] = tuple(s.name for s in STAGE_REGISTRY if s.end_to_end and s.p_frame)
"""The summed stages that can take time on a P-frame: the bench table's stage columns."""


class StageTimer:
    """Device-synchronised wall-clock times of consecutive stages, ms (``MotionUpdater.stage_ms``): each :meth:`mark`
    closes the stage that began at the previous mark (or at construction). Disabled, it neither synchronises nor
    records, so an untimed step makes no host wait."""

    def __init__(self, device, enabled: bool):
        self.device, self.enabled = device, bool(enabled)
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def mark(self, name: str) -> None:
        """Close stage ``name``: its time since the previous mark, after the device finished its work."""
        if self.enabled:
            import warp as wp  # deferred: the command line reads the stage registry without loading warp

            wp.synchronize_device(self.device)
            now = time.perf_counter()
            self.ms[name] = (now - self._t) * 1e3
            self._t = now
