"""Warm refits at the I-frames: the keyframe of every I-frame after the first is the streamed model at that instant,
refined for N iterations against the decoded I-frame pictures of the train cameras (never a held-out camera).

:class:`RefitKeyframes` is a keyframe source (:class:`~codgs_warp.io.keyframes.KeyframeSource`) for the
:class:`~codgs_warp.stream.StreamController`: the first keyframe comes from the source it wraps (or the dataset's);
at a later I-frame it reads the controller's current codec Gaussians, decodes the train cameras' frame (in order, one
decoder per camera, apart from the stream's reader) and runs :class:`~codgs_warp.fitting.KeyframeFitter` with the
``refit`` preset (lower rates, no opacity reset, densification bounded to ``max_growth`` times the count). The GOP then
starts from a model that saw the new content. ``N = 0`` installs the streamed model itself (the stream propagates
through the I-frame).

::

    ctl = StreamController(ds, "medium", keyframes=RefitKeyframes(ds, 200))
    ctl.keyframe_source.attach(ctl)
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace

from .fitting import FIT_PRESETS, FitConfig, KeyframeFitter
from .io.keyframes import KeyframeSource, open_keyframes
from .io.videos import SequentialFrames

__all__ = ["RefitKeyframes"]


class RefitKeyframes(KeyframeSource):
    """A keyframe source that refits every keyframe after the first (module docstring).

    Args:
        dataset: the dataset being streamed (its train cameras, videos and, without ``base``, its keyframes).
        iterations: N, the Adam steps of a refit (0: the streamed model as it is).
        base: the source of the first keyframe (a path any form :func:`~codgs_warp.io.keyframes.open_keyframes`
            takes, a :class:`KeyframeSource`, or None: the dataset's keyframes).
        config: the fit settings (default the ``refit`` preset).
        max_growth: densification bound, as a multiple of the streamed model's count.
        seed: seed of the splits.

    Attributes:
        refits: one dict per refit: frame, iterations, ms, gaussians before and after, train PSNR before and after.
    """

    def __init__(
        self,
        dataset,
        iterations: int,
        *,
        base=None,
        config: FitConfig | str = "refit",
        max_growth: float = 1.2,
        seed: int = 0,
    ):
        if isinstance(base, (str, bytes)) or hasattr(base, "__fspath__"):
            base = open_keyframes(base)
        self.base = base
        self.dataset = dataset
        if int(iterations) < 0:
            raise ValueError(f"--refit-keyframes: the iterations of a refit must be >= 0, got {iterations}")
        self.iterations = int(iterations)
        self.config = FIT_PRESETS[config] if isinstance(config, str) else config
        if not max_growth >= 1.0:
            raise ValueError(f"RefitKeyframes: 'max_growth' must be >= 1, got {max_growth}")
        self.max_growth = float(max_growth)
        self.seed = int(seed)
        self.controller = None
        self.refits: list[dict] = []
        self._frames = None
        path = base.path if base is not None else str(getattr(dataset, "root", "dataset"))
        super().__init__("refit", path, list(range(int(dataset.num_frames))), cameras=getattr(base, "cameras", None))

    def attach(self, controller) -> None:
        """The controller whose streamed model is refitted (call after constructing it with this source)."""
        self.controller = controller

    def describe(self) -> str:
        first = self.base.describe() if self.base is not None else f"{self.path} (the dataset's keyframes)"
        return f"{first} for the first keyframe; warm refits of {self.iterations} iterations at the later I-frames"

    def _first(self, t: int, device):
        if self.base is not None:
            return self.base.load(t, device=device)
        ds = self.dataset
        if t in set(ds.keyframe_indices):
            g = ds.load_keyframe(t, device=device)
            return g.to(device) if g is not None and device is not None and g.device != device else g
        return None

    def _pictures(self, t: int):
        """The train cameras that have a decoded picture at frame ``t``, their pictures and the names of the others:
        (rig, uint8 [C',H,W,3], names). A camera whose video ended before ``t`` (cut or damaged) is skipped with a
        warning naming it and the frame (the refit fits the others); ``ValueError`` naming the frame when none is left.
        """
        ds = self.dataset
        if self._frames is None:
            self._frames = SequentialFrames(list(ds.train_videos), [None] * ds.train.count, ds.num_frames)
        imgs = self._frames.get(t)
        missing = set(self._frames.missing(t))
        if not missing:
            return ds.train, imgs, []
        names = [ds.train.names[c] for c in sorted(missing)]
        if len(missing) == ds.train.count:
            raise ValueError(
                f"{ds.root}: frame {t} decodes in none of the train cameras' videos ({', '.join(names)}: cut or "
                "damaged before it); the warm refit at this I-frame has no picture to fit"
            )
        warnings.warn(
            f"{ds.root}: the warm refit at I-frame {t} skips train camera(s) {', '.join(names)}: frame {t} does not "
            "decode (the video is cut or damaged before it); it fits the other cameras' pictures"
        )
        keep = [c for c in range(ds.train.count) if c not in missing]
        return ds.train.subset(keep), imgs[keep], names

    def load(self, t: int, device=None):
        """The keyframe of frame ``t``: the first from the base source; later ones refitted from the streamed model."""
        ctl = self.controller
        current = None if ctl is None else ctl.gaussians
        if current is None:
            return self._first(int(t), device)
        t0 = time.perf_counter()
        start = current.copy()
        if self.iterations == 0:
            self._record(
                ctl,
                {
                    "frame": int(t),
                    "iterations": 0,
                    "ms": (time.perf_counter() - t0) * 1e3,
                    "gaussians_before": start.count,
                    "gaussians_after": start.count,
                },
            )
            return start
        ds = self.dataset
        rig, images, skipped = self._pictures(int(t))
        cfg = replace(
            self.config, max_gaussians=int(self.max_growth * start.count), sh_degree=start.sh_degree
        )  # the model's own degree
        fitter = KeyframeFitter(
            rig,
            images,
            config=cfg,
            device=device if device is not None else start.device,
            background=ds.background,
            seed=self.seed + int(t),
        )
        res = fitter.fit(start, iterations=self.iterations)
        h = res.history
        self._record(
            ctl,
            {
                "frame": int(t),
                "iterations": self.iterations,
                "ms": (time.perf_counter() - t0) * 1e3,
                "gaussians_before": start.count,
                "gaussians_after": res.gaussians.count,
                "train_psnr_before": h[0]["psnr"] if h else None,
                "train_psnr_after": res.train_psnr,
                **({"skipped_cameras": skipped} if skipped else {}),
            },
        )
        return res.gaussians

    def _record(self, ctl, rec: dict) -> None:
        """Keep ``rec`` in :attr:`refits` and in the stream's result (``metrics.json``'s ``refits``)."""
        self.refits.append(rec)
        result = getattr(ctl, "result", None)
        if result is not None:
            result.info.setdefault("refits", []).append(rec)

    def close(self) -> None:
        if self._frames is not None:
            self._frames.close()
            self._frames = None
