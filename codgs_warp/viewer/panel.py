"""The viewer's GUI panel: the widgets of the page's side panel, what their events do, and the status and stats text.

:class:`ViewerPanel` builds the folders in the order the page shows them (Playback, View, Overlays, Stream), binds
each widget to the :class:`~codgs_warp.viewer.player.StreamPlayer` (playback, preset) or to the
:class:`~codgs_warp.viewer.app.ViewerServer` (what the tabs render, the overlays), and writes the two markdown panels
that follow the stream: the playback status and the frame's stats. The overlays read their settings from the panel's
widgets (:mod:`codgs_warp.viewer.app`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..stages import END_TO_END_STAGES
from .history import HistoryFrame
from .player import PRESET_NAMES

if TYPE_CHECKING:  # the server builds the panel: an import for the annotations only
    from .app import ViewerServer

__all__ = ["ViewerPanel", "SHOW_MODES"]

SHOW_MODES = ("stream", "stream | keyframe", "stream | reference")
"""What the main view shows: the streamed Gaussians; beside them the GOP's static keyframe at the same camera; or
beside them the reference image of a held-out camera (choosing it looks through that camera). Each half keeps the
browser camera's vertical field of view (a centred crop); the 3D scene (frustums, overlays) is hidden in the two
side-by-side modes, where it would not line up with the halves."""


def _fmt(v, spec: str, unit: str = "") -> str:
    """``v`` formatted with ``spec`` and ``unit``, or "–" when it is missing or not finite."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "–"
    return format(v, spec) + unit if math.isfinite(v) else "–"


class ViewerPanel:
    """The side panel of the viewer ``app``'s page, shared by every tab.

    Its widgets are attributes (``play_button``, ``frame_slider``, ``show_dd``, ``corr_box``, ``mv_image``, ...,
    ``ref_dd`` None without held-out cameras); their events drive ``app.player`` and ``app``.
    """

    def __init__(self, app: ViewerServer):
        self.app = app
        self.player = p = app.player
        self._md_text: dict[int, str] = {}
        gui = app.server.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.set_panel_label("codgs-warp view")
        self._playback_folder(gui, p)
        self._view_folder(gui, p)
        self._overlays_folder(gui, p)
        self._stream_folder(gui, p)
        self._bind_playback(p)
        self._bind_view(p)
        self._bind_overlays(p)

    # ------------------------------------------------------------------ the folders, in page order
    def _playback_folder(self, gui, p) -> None:
        """Play, pause, step back and forward, the frame slider over the frames streamed, speed, loop, status."""
        with gui.add_folder("Playback"):
            self.play_button = gui.add_button("Play", icon=None, visible=not p.playing, hint="play the stream")
            self.pause_button = gui.add_button("Pause", visible=p.playing, hint="pause (the stream waits too)")
            self.step_back = gui.add_button("Step back", hint="previous frame held")
            self.step_fwd = gui.add_button("Step forward", hint="next frame (streamed if needed)")
            self.frame_slider = gui.add_slider(
                "Frame",
                min=0,
                max=max(1, p.num_frames - 1),
                step=1,
                initial_value=0,
                hint="frames already streamed (kept up to --history-mb)",
            )
            self.speed_slider = gui.add_slider(
                "Speed",
                min=0.1,
                max=4.0,
                step=0.1,
                initial_value=float(min(max(p.speed, 0.1), 4.0)),
                hint="x the dataset's frame rate",
            )
            self.loop_box = gui.add_checkbox("Loop", initial_value=p.loop)
            self.status_md = gui.add_markdown("starting…")

    def _view_folder(self, gui, p) -> None:
        """What the main view shows, a camera to look through, the held-out reference, the render size, frustums."""
        with gui.add_folder("View"):
            self.show_dd = gui.add_dropdown("Show", SHOW_MODES, initial_value=SHOW_MODES[0])
            names = ["free"] + [f"train {n}" for n in p.train.names] + [f"held-out {n}" for n in p.test.names]
            self.through_dd = gui.add_dropdown("Look through", names, initial_value="free", hint="or click a frustum")
            if p.test.count:
                self.ref_dd = gui.add_dropdown(
                    "Reference",
                    [f"held-out {n}" for n in p.test.names],
                    initial_value=f"held-out {p.test.names[0]}",
                    hint="held-out camera of 'stream | reference'",
                )
            else:
                self.ref_dd = None
            self.size_slider = gui.add_slider(
                "Max size",
                min=64,
                max=2048,
                step=32,
                initial_value=int(min(max(self.app.max_size, 64), 2048)),
                hint="longest side of a full-resolution render, px",
            )
            self.frustum_box = gui.add_checkbox("Frustums", initial_value=True)

    def _overlays_folder(self, gui, p) -> None:
        """The 3D overlays of the P-frame (lifted motion vectors, voxel motion field) and one camera's vectors."""
        with gui.add_folder("Overlays"):
            self.corr_box = gui.add_checkbox(
                "Lifted MVs",
                initial_value=False,
                hint="the 3D correspondences p_s -> p_d lifted from the motion vectors, coloured by camera",
            )
            self.voxel_box = gui.add_checkbox(
                "Voxel motion field", initial_value=False, hint="valid voxels coloured by motion"
            )
            self.scale_dd = gui.add_dropdown("Voxel scale", ["all"], initial_value="all")
            self.invalid_box = gui.add_checkbox("Invalid voxels", initial_value=False)
            self.exaggerate = gui.add_slider(
                "Exaggerate", min=1, max=200, step=1, initial_value=20, hint="motion drawn this many times its length"
            )
            self.mv_box = gui.add_checkbox(
                "Motion vectors", initial_value=False, hint="the codec's vectors of one train camera"
            )
            self.mv_dd = gui.add_dropdown(
                "MV camera", [f"train {n}" for n in p.train.names], initial_value=f"train {p.train.names[0]}"
            )
            self.mv_image = gui.add_image(np.full((8, 8, 3), 40, np.uint8), label="motion vectors", visible=False)
            self.overlay_md = gui.add_markdown("")

    def _stream_folder(self, gui, p) -> None:
        """The update preset (a change restarts the stream) and the frame's stats."""
        with gui.add_folder("Stream"):
            self.preset_dd = gui.add_dropdown(
                "Preset", PRESET_NAMES, initial_value=p.preset, hint="restarts from the last I-frame"
            )
            self.stats_md = gui.add_markdown("waiting for the first frame…")

    # ------------------------------------------------------------------ what the widgets do
    def _bind_playback(self, p) -> None:
        """The playback widgets move the player's playhead (a slider echo of the playhead itself is ignored)."""

        @self.play_button.on_click
        def _(ev) -> None:
            p.play()

        @self.pause_button.on_click
        def _(ev) -> None:
            p.pause()

        @self.step_back.on_click
        def _(ev) -> None:
            p.step(-1)

        @self.step_fwd.on_click
        def _(ev) -> None:
            p.step(+1)

        @self.frame_slider.on_update
        def _(ev) -> None:
            if ev.client is not None:  # a user's move, not the playhead's echo
                p.seek(int(self.frame_slider.value))

        @self.speed_slider.on_update
        def _(ev) -> None:
            p.speed = float(self.speed_slider.value)

        @self.loop_box.on_update
        def _(ev) -> None:
            p.loop = bool(self.loop_box.value)

    def _bind_view(self, p) -> None:
        """The view widgets change what the tabs render (the server's show mode, reference, size, frustums)."""
        app = self.app

        @self.show_dd.on_update
        def _(ev) -> None:
            app.set_show_mode(self.show_dd.value, ev.client)

        @self.through_dd.on_update
        def _(ev) -> None:
            v = self.through_dd.value
            if ev.client is None or v == "free":
                return
            kind, _, name = v.partition(" ")
            rig = app.rigs[kind]
            app.look_through(ev.client, kind, list(rig.names).index(name))
            self.through_dd.value = "free"  # an action, not a state: the same camera can be chosen again

        if self.ref_dd is not None:

            @self.ref_dd.on_update
            def _(ev) -> None:
                app.set_reference(list(p.test.names).index(self.ref_dd.value.partition(" ")[2]), ev.client)

        @self.size_slider.on_update
        def _(ev) -> None:
            app.set_max_size(int(self.size_slider.value))

        @self.frustum_box.on_update
        def _(ev) -> None:
            app.show_frustums(bool(self.frustum_box.value))

    def _bind_overlays(self, p) -> None:
        """An overlay setting redraws the overlays; the preset restarts the stream (a user's choice only)."""
        for box in (
            self.corr_box,
            self.voxel_box,
            self.scale_dd,
            self.invalid_box,
            self.exaggerate,
            self.mv_box,
            self.mv_dd,
        ):
            box.on_update(lambda ev: self.app.overlays_changed())

        @self.preset_dd.on_update
        def _(ev) -> None:
            if ev.client is not None:
                p.set_preset(self.preset_dd.value)

    # ------------------------------------------------------------------ the text that follows the stream
    def set_content(self, md, text: str) -> None:
        """Set a markdown panel only when its text changes (each assignment is a message to every tab)."""
        if self._md_text.get(id(md)) != text:
            md.content = text
            self._md_text[id(md)] = text

    def update_controls(self, frame: HistoryFrame | None) -> None:
        """The playback widgets and the status text from the player's :meth:`~StreamPlayer.status`: play or pause,
        the slider on the frame shown, the preset, what is kept, a restart or an error."""
        p = self.player
        st = p.status()
        self.play_button.visible = not st["playing"]
        self.pause_button.visible = st["playing"]
        if frame is not None:
            self.frame_slider.value = int(frame.index)
        if self.preset_dd.value != st["preset"]:
            self.preset_dd.value = st["preset"]
        lines = []
        what = f"playing at {st['speed']:.1f}×" if st["playing"] else "paused"
        fr = "–" if st["frame"] is None else str(st["frame"])
        lines.append(f"**frame {fr}** of 0–{st['num_frames'] - 1} · {what}")
        if st["kept"]:
            lo, hi, n = st["kept"]
            lines.append(
                f"kept: {n} frames ({lo}–{hi}), {st['history_bytes'] / 2**20:.1f} of {st['history_limit'] / 2**20:.0f} "
                "MiB" + (f", {st['evicted']} dropped" if st["evicted"] else "")
            )
        if st["restarting_from"] is not None:
            lines.append(f"restarting from I-frame {st['restarting_from']} with **{st['preset']}**…")
        elif st["target"] != st["frame"] and st["frame"] is not None:
            lines.append(f"streaming frame {st['target']}…")
        if st["error"]:
            lines.append(f"**stream stopped:** {st['error']}")
        self.set_content(self.status_md, "  \n".join(lines))

    def update_stats(self, frame: HistoryFrame | None) -> None:
        """The stats text of ``frame``: its stage times (ms), PSNR / SSIM on the held-out cameras, motion error."""
        if frame is None:
            return
        p = self.player
        ms = frame.ms
        rows = [
            (k, ms[k]) for k in END_TO_END_STAGES + ("end_to_end",) if k in ms
        ]  # the stages the sum adds, then the sum
        out = [
            f"**frame {frame.index}** ({frame.kind}) · preset **{frame.preset}** · {frame.means.shape[0]:,} Gaussians"
            + (" · update rolled back (NaN)" if frame.skipped else ""),
            "",
            "| stage | ms |",
            "|---|---:|",
        ]
        out += [f"| {k.replace('_', ' ')} | {v:.1f} |" for k, v in rows]
        m = frame.metrics
        out.append("")
        if math.isfinite(m.get("psnr", math.nan)):
            per = ", ".join(f"{n}: {_fmt(v, '.2f', ' dB')}" for n, v in zip(p.test.names, m.get("psnr_per_camera", [])))
            out.append(
                f"PSNR **{_fmt(m['psnr'], '.2f', ' dB')}** · SSIM **{_fmt(m.get('ssim'), '.4f')}** on the held-out "
                f"cameras (PSNR of {per})"
            )
        else:
            out.append("PSNR / SSIM: no reference image for this frame")
        if math.isfinite(m.get("motion_error_mm", math.nan)):
            out.append("")
            out.append(f"motion error {_fmt(m['motion_error_mm'], '.2f', ' mm')} (against the ground truth)")
        self.set_content(self.stats_md, "\n".join(out))
