"""``codgs-warp view``: a browser viewer of the live free-viewpoint video (application code on top of the library).

The library never imports this package. Its modules, bottom to top:

* :mod:`codgs_warp.viewer.camera` — the browser camera (viser: camera->world ``wxyz`` / ``position``, vertical fov,
  canvas size; OpenCV axes) to and from :class:`codgs_warp.Camera` (NumPy only);
* :mod:`codgs_warp.viewer.history` — the streamed frames kept for the slider, within a memory limit;
* :mod:`codgs_warp.viewer.source` — what is streamed: the dataset, its keyframes, the stream controller's options;
* :mod:`codgs_warp.viewer.player` — the stream on a background thread and the shared playhead;
* :mod:`codgs_warp.viewer.compose` — renders of held frames at any camera, side-by-side images, overlay geometry;
* :mod:`codgs_warp.viewer.panel` — the page's side panel: its widgets, what they do, the status and stats text;
* :mod:`codgs_warp.viewer.app` — the viser server: per-tab render threads, panels, frustums, overlays
  (needs the ``view`` extra).

The ``view`` subcommand that starts it is :mod:`codgs_warp.cli.view`.
"""
