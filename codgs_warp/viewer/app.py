"""The browser viewer's server: a viser page with the novel view rendered by our rasterizer, panels and overlays.

Each browser tab (viser client) gets a render thread that reads the tab's camera (pose, vertical field of view,
canvas size), renders the frame on display with :class:`~codgs_warp.viewer.compose.ViewRenderer` and sends it
as the page's background image (JPEG), with its depth so that the 3D overlays are hidden behind the splats.
While the camera moves, it renders at the resolution that fits ``moving_ms`` per frame (from the measured cost per
pixel); once the camera rests (``REST_S``), at the canvas size (at most ``max_size`` on the long side), whether the
stream plays or not: a playing stream at rest is shown at full resolution, at the rate the device renders it.
Bandwidth thus follows the canvas, not the number of Gaussians (the nerfview pattern).

Everything else is shared by all tabs: the playhead (:class:`~codgs_warp.viewer.player.StreamPlayer`), the GUI
panel (:class:`~codgs_warp.viewer.panel.ViewerPanel`, whose widgets call the server's setters) and the scene: the
rig's cameras as frustums (held-out ones red; a click looks through one), and the current P-frame's overlays from
:mod:`codgs_warp.viewer.compose`. Closing a tab stops only its render thread.
"""

from __future__ import annotations

import contextlib
import io
import math
import socket
import sys
import threading
import time

import numpy as np

from .camera import fit_size, quat_to_matrix, viewer_camera, viewer_pose
from .compose import (
    ViewRenderer,
    correspondence_segments,
    fit_cover,
    motion_vector_image,
    put_label,
    side_by_side,
    voxel_overlay,
)
from .history import HistoryFrame
from .panel import SHOW_MODES, ViewerPanel
from .player import StreamPlayer

__all__ = ["ViewerServer", "ClientView", "PortInUseError", "check_port_free", "SHOW_MODES", "VISER_VERSION", "REST_S"]

VISER_VERSION = "1.1.1"
"""The viser release the viewer is built and tested against (pinned by the ``view`` extra)."""

_TRAIN_COLOUR = (40, 110, 220)
_TEST_COLOUR = (220, 40, 40)
REST_S = 0.25  # seconds without camera motion before the full-resolution render


class PortInUseError(OSError):
    """The address the viewer should listen on is taken (or cannot be used)."""


def check_port_free(host: str, port: int) -> None:
    """Raise :class:`PortInUseError` (one line) when nothing can listen on ``host:port``; port 0 (any) passes."""
    if int(port) == 0:
        return
    if not 0 < int(port) < 65536:
        raise PortInUseError(f"--port {port}: not a TCP port (1..65535, or 0 for any free one)")
    try:
        infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise PortInUseError(f"--host {host}: not an address of this machine ({e.strerror})") from None
    fam, _, _, _, addr = infos[0]
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        # as the server will: a closed port in TIME_WAIT is free
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as e:
            if e.errno in (98, 48, 10048):  # EADDRINUSE (Linux, macOS, Windows)
                raise PortInUseError(
                    f"{host}:{port} is already in use (another codgs-warp view?); stop it or choose another --port"
                ) from None
            raise PortInUseError(f"{host}:{port}: cannot listen there ({e.strerror})") from None


def _world_up(rig) -> np.ndarray:
    """Unit world vector most cameras call up (-y of the camera axes), snapped to a world axis within 15 degrees."""
    ups = -np.asarray(rig.viewmats)[:, 1, :3]  # row 1 of R_cw = camera y axis in world coordinates
    u = ups.mean(0)
    n = np.linalg.norm(u)
    if not n > 1e-9:
        return np.array([0.0, 0.0, 1.0])
    u = u / n
    k = int(np.argmax(np.abs(u)))
    if abs(u[k]) > math.cos(math.radians(15)):
        u = np.zeros(3)
        u[k] = 1.0 if ups.mean(0)[k] > 0 else -1.0
    return u


class ClientView(threading.Thread):
    """The render loop of one browser tab."""

    def __init__(self, app: "ViewerServer", client):
        super().__init__(name=f"codgs-view-client{client.client_id}", daemon=True)
        self.app = app
        self.client = client
        self.renderer = ViewRenderer(app.player.device, app.player.background, lock=app.player.device_lock)
        self.wake = threading.Event()
        self.running = True
        self.moved_at = time.monotonic()
        self.last_key = None
        self.ms_per_px: float | None = None
        self.renders = 0
        self._failed = None

        @client.camera.on_update
        def _(_cam) -> None:
            self.moved_at = time.monotonic()
            self.wake.set()

    def run(self) -> None:
        while self.running:
            self.wake.wait(0.1)
            self.wake.clear()
            if not self.running:
                break
            try:
                self.render_once()
                self._failed = None
            except Exception as e:  # noqa: BLE001 - one tab's failure is reported once, the others go on
                msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                if msg != self._failed:
                    sys.stderr.write(
                        f"codgs-warp: warning: view: render for tab {self.client.client_id} failed: {msg}\n"
                    )
                    self._failed = msg
                time.sleep(0.2)

    def _camera_state(self):
        cam = self.client.camera
        try:
            return (
                np.array(cam.wxyz, dtype=np.float64),
                np.array(cam.position, dtype=np.float64),
                float(cam.fov),
                int(cam.image_width),
                int(cam.image_height),
            )
        except AssertionError:  # no camera message from this tab yet
            return None

    def render_once(self) -> None:
        app = self.app
        frame = app.player.current
        state = self._camera_state()
        if frame is None or state is None:
            return
        wxyz, pos, fov, Wc, Hc = state
        if Wc <= 0 or Hc <= 0:
            return
        now = time.monotonic()
        # the camera moves: the preview; at rest full resolution, playing or not
        active = (now - self.moved_at) < REST_S
        full_w, full_h = fit_size(Wc, Hc, app.max_size)
        w, h = full_w, full_h
        if active:
            budget_px = app.moving_ms / self.ms_per_px if self.ms_per_px else 160 * 100
            s = min(1.0, math.sqrt(budget_px / float(full_w * full_h)))
            s = max(s, min(1.0, 96.0 / max(full_w, full_h)))  # never below ~96 px on the long side
            w, h = max(2, int(full_w * s)), max(2, int(full_h * s))
        mode = app.show_mode
        key = (
            frame,
            mode,
            tuple(np.round(wxyz, 7)),
            tuple(np.round(pos, 7)),
            round(fov, 7),
            w,
            h,
            app.reference_index,
            app.version,
        )
        if key == self.last_key:
            return
        depth = None
        if mode == "stream":
            img, depth = self.renderer.render(frame, viewer_camera(wxyz, pos, fov, w, h), depth=app.depth_composite)
            ms = self.renderer.last_ms
        else:
            hw = max(1, w // 2)
            cam = viewer_camera(wxyz, pos, fov, hw, h)
            left, _ = self.renderer.render(frame, cam)
            ms = self.renderer.last_ms
            put_label(left, f"stream, frame {frame.index} ({frame.kind})")
            if mode == "stream | keyframe":
                right, _ = self.renderer.render(frame, cam, static=True)
                ms += self.renderer.last_ms
                put_label(right, f"static keyframe {frame.keyframe[1]}")
            else:
                ref, name = app.reference_image(frame.index)
                bg = tuple(int(round(255 * c)) for c in app.player.background)
                right = fit_cover(ref, hw, h, bg) if ref is not None else np.zeros((h, hw, 3), np.uint8)
                put_label(right, f"reference, held-out {name}" if ref is not None else "no reference image")
            img = side_by_side(left, right)
        px = float(img.shape[0] * img.shape[1])
        self.ms_per_px = ms / px if self.ms_per_px is None else 0.7 * self.ms_per_px + 0.3 * ms / px
        self.client.scene.set_background_image(img, format="jpeg", jpeg_quality=80 if active else 92, depth=depth)
        self.client.flush()
        self.last_key = key
        self.renders += 1


class ViewerServer:
    """Serves the viewer of ``player`` on ``http://host:port``.

    Args:
        player: the :class:`StreamPlayer` to show (started by the caller).
        host: interface to listen on (127.0.0.1: this machine only).
        port: TCP port; 0 picks a free one (see :attr:`port`). A taken port raises :class:`PortInUseError`.
        max_size: longest side (pixels) of a full-resolution render; larger canvases are upscaled by the browser.
        moving_ms: time budget of one render while the camera moves (sets its resolution).
        depth_composite: send the render's depth so that overlays and frustums hide behind the splats.
    """

    def __init__(
        self,
        player: StreamPlayer,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        max_size: int = 1280,
        moving_ms: float = 80.0,
        depth_composite: bool = True,
    ):
        import viser  # optional dependency (the ``view`` extra)

        if int(max_size) < 16:
            raise ValueError(f"--max-size must be at least 16 pixels, got {max_size}")
        check_port_free(host, port)
        self.player = player
        self.host = host
        self.max_size = int(max_size)
        self.moving_ms = float(moving_ms)
        self.depth_composite = bool(depth_composite)
        self.show_mode = SHOW_MODES[0]
        self.reference_index = 0
        self.version = 0  # bumped when a setting changes what a tab renders
        self._views: dict[int, ClientView] = {}
        self._views_lock = threading.Lock()
        self._ref_cache: tuple | None = None
        self._ref_lock = threading.Lock()
        self._dirty = threading.Event()
        self._stopping = False
        self._overlay_handles: dict[str, object] = {}
        self._overlay_key = None
        self._mv_key = None
        self._mv_renderer = ViewRenderer(player.device, player.background, lock=player.device_lock)

        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own address box; the command prints ours
            self.server = viser.ViserServer(host=host, port=int(port), verbose=False, label="codgs-warp view")
        self.port = int(self.server.get_port())
        if int(port) != 0 and self.port != int(port):  # taken between the check and the bind: viser moved on
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
            raise PortInUseError(
                f"{host}:{port} is already in use (another codgs-warp view?); stop it or choose another --port"
            )
        shown = f"[{host}]" if ":" in host else host
        self.url = f"http://{shown}:{self.port}"

        self._setup_scene()
        self.panel = ViewerPanel(self)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        player.add_listener(self._dirty.set)
        self._ui = threading.Thread(target=self._ui_loop, name="codgs-view-ui", daemon=True)
        self._ui.start()

    # ------------------------------------------------------------------ scene
    def _setup_scene(self) -> None:
        p = self.player
        sc = self.server.scene
        self.up = _world_up(p.train)
        sc.set_up_direction(tuple(float(x) for x in self.up))
        centres = np.concatenate([p.train.centers, p.test.centers]) if p.test.count else p.train.centers
        pts = p.first_keyframe_means()
        pts = pts if pts is not None and len(pts) else centres
        self.scene_centre = np.median(pts, axis=0)
        self.extent = float(max(np.ptp(np.concatenate([pts, centres]), axis=0).max(), 1e-3))
        self.rigs = {"train": p.train, "held-out": p.test}
        self.frustums = []
        scale = 0.06 * self.extent
        for kind, rig, colour in (("train", p.train, _TRAIN_COLOUR), ("held-out", p.test, _TEST_COLOUR)):
            for i in range(rig.count):
                wxyz, pos, fov, aspect = viewer_pose(rig[i])
                h = sc.add_camera_frustum(
                    f"/cameras/{kind}/{rig.names[i]}",
                    fov=fov,
                    aspect=aspect,
                    scale=scale,
                    color=colour,
                    wxyz=wxyz,
                    position=pos,
                    thickness=2.0,
                    thickness_units="screen",
                )
                h.on_click(lambda ev, kind=kind, i=i: self.look_through(ev.client, kind, i))
                self.frustums.append(h)
                if kind == "held-out":
                    self.frustums.append(
                        sc.add_label(
                            f"/cameras/{kind}/{rig.names[i]}/label",
                            f"held-out {rig.names[i]}",
                            position=(0.0, 0.0, 0.0),
                        )
                    )
        # the browser's first view (and its "Reset View"): the first held-out camera, else the first train camera
        kind, i = ("held-out", 0) if p.test.count else ("train", 0)
        wxyz, pos, fov, _ = viewer_pose(self.rigs[kind][i])
        ic = self.server.initial_camera
        ic.position = tuple(float(x) for x in pos)
        ic.look_at = tuple(float(x) for x in self._look_at(pos, wxyz))
        ic.up = tuple(float(x) for x in self.up)
        ic.fov = float(fov)

    def _look_at(self, pos, wxyz) -> np.ndarray:
        """The point ``client.camera.look_at`` gets for a camera at ``pos`` looking along ``wxyz``'s z axis: where the
        view axis passes the scene centre (at least 5 % of the scene's extent ahead)."""
        fwd = quat_to_matrix(wxyz)[:, 2]
        d = float(np.dot(self.scene_centre - pos, fwd))
        return np.asarray(pos) + fwd * max(d, 0.05 * self.extent)

    def look_through(self, client, kind: str, index: int) -> None:
        """Put ``client``'s camera at camera ``index`` of the ``kind`` rig ("train" | "held-out")."""
        if client is None:
            return
        cam = self.rigs[kind][index]
        wxyz, pos, fov, _ = viewer_pose(cam)
        with client.atomic():
            client.camera.fov = float(fov)
            client.camera.position = pos
            client.camera.wxyz = wxyz
            client.camera.look_at = self._look_at(pos, wxyz)
        if kind == "held-out":
            self.reference_index = int(index)
            self.version += 1
        with self._views_lock:
            v = self._views.get(client.client_id)
        if v is not None:
            v.moved_at = time.monotonic()
            v.wake.set()

    # ------------------------------------------------------------------ settings (the panel's widgets call these)
    def set_show_mode(self, mode: str, client=None) -> None:
        """Show ``mode`` (one of :data:`SHOW_MODES`) in every tab; choosing the reference mode from ``client`` looks
        through the reference camera there."""
        self.show_mode = mode
        self.version += 1
        # frustums and overlays are drawn for the whole canvas: they would not line up with the halves
        self.server.scene.set_global_visibility(self.show_mode == SHOW_MODES[0])
        if self.show_mode == "stream | reference" and client is not None and self.player.test.count:
            self.look_through(client, "held-out", self.reference_index)
        self.wake_views()

    def set_reference(self, index: int, client=None) -> None:
        """Compare with held-out camera ``index`` in the reference mode (where ``client`` then looks through it)."""
        self.reference_index = index
        self.version += 1
        if client is not None and self.show_mode == "stream | reference":
            self.look_through(client, "held-out", self.reference_index)
        self.wake_views()

    def set_max_size(self, max_size: int) -> None:
        """Render full-resolution frames at most ``max_size`` pixels on the long side from now on."""
        self.max_size = int(max_size)
        self.wake_views()

    def show_frustums(self, on: bool) -> None:
        """Show or hide the rig's frustums (and the held-out cameras' labels)."""
        for h in self.frustums:
            h.visible = bool(on)

    def overlays_changed(self) -> None:
        """An overlay setting changed: the panel thread redraws the overlays."""
        self._dirty.set()

    # ------------------------------------------------------------------ clients
    def _on_connect(self, client) -> None:
        v = ClientView(self, client)
        with self._views_lock:
            if self._stopping:
                return
            self._views[client.client_id] = v
        v.start()
        v.wake.set()

    def _on_disconnect(self, client) -> None:
        with self._views_lock:
            v = self._views.pop(client.client_id, None)
        if v is not None:
            v.running = False
            v.wake.set()

    def wake_views(self) -> None:
        """Wake every tab's render thread (what it renders may have changed)."""
        with self._views_lock:
            views = list(self._views.values())
        for v in views:
            v.wake.set()

    @property
    def clients(self) -> int:
        """Tabs connected now."""
        with self._views_lock:
            return len(self._views)

    def reference_image(self, t: int) -> tuple[np.ndarray | None, str]:
        """(uint8 [H,W,3] reference image of the selected held-out camera at frame ``t`` or None, camera name)."""
        p = self.player
        if not p.test.count:
            return None, ""
        c = min(self.reference_index, p.test.count - 1)
        with self._ref_lock:
            if self._ref_cache is None or self._ref_cache[0] != t:
                refs = p.dataset.reference_images(t)
                self._ref_cache = (t, None if refs is None else np.asarray(refs))
            refs = self._ref_cache[1]
        return (None if refs is None else refs[c]), p.test.names[c]

    # ------------------------------------------------------------------ panels and overlays
    def _ui_loop(self) -> None:
        last_frame = None
        while not self._stopping:
            self._dirty.wait(0.5)
            self._dirty.clear()
            if self._stopping:
                break
            try:
                frame = self.player.current
                self.panel.update_controls(frame)
                if frame is not last_frame:
                    last_frame = frame
                    self.wake_views()
                    self.panel.update_stats(frame)
                self._update_overlays(frame)
            except Exception as e:  # noqa: BLE001 - the panel must not take the server down
                sys.stderr.write(
                    "codgs-warp: warning: view: panel update failed: "
                    f"{str(e).splitlines()[0] if str(e) else type(e).__name__}\n"
                )
                time.sleep(0.2)

    def _update_overlays(self, frame: HistoryFrame | None) -> None:
        """The 3D overlays of ``frame`` as the panel's Overlays folder asks (redrawn only when that or the frame
        changed), their notes in the panel, then the motion-vector image."""
        w = self.panel
        fields = frame.voxel_fields if frame is not None else None
        if fields:
            opts = ["all"] + [f"s{k + 1} = {f.scale:.3g} m" for k, f in enumerate(fields)]
            if tuple(w.scale_dd.options) != tuple(opts):
                keep = w.scale_dd.value if w.scale_dd.value in opts else "all"
                w.scale_dd.options = opts
                w.scale_dd.value = keep
        key = (
            frame,
            w.corr_box.value,
            w.voxel_box.value,
            w.scale_dd.value,
            w.invalid_box.value,
            float(w.exaggerate.value),
        )
        if key != self._overlay_key:
            self._overlay_key = key
            want, notes = self._overlay_specs(frame, fields)
            self._draw_overlays(want)
            w.set_content(w.overlay_md, "  \n".join(notes))
        self._update_motion_vectors(frame)

    def _overlay_specs(self, frame: HistoryFrame | None, fields) -> tuple[dict[str, tuple], list[str]]:
        """What the overlays of ``frame`` should be: {scene name: ("lines", segments, colours) | ("points", points,
        colours, size)} for the lifted correspondences and the chosen scales' voxel fields, and one note per item."""
        w = self.panel
        k = float(w.exaggerate.value)
        want: dict[str, tuple] = {}
        notes = []
        if frame is not None and frame.kind != "P":
            notes.append(f"frame {frame.index} is an I-frame: the keyframe, no motion")
        if w.corr_box.value and frame is not None and frame.correspondences is not None:
            ps, pd, cam = frame.correspondences
            pts, col = correspondence_segments(ps, pd, cam, self.player.train.count, exaggerate=k)
            if len(pts):
                want["/overlays/correspondences"] = ("lines", pts, col)
            notes.append(f"{len(ps):,} correspondences (x{k:g}, coloured by camera)")
        if w.voxel_box.value and fields:
            sel = w.scale_dd.value
            for s, f in enumerate(fields):
                if sel != "all" and not sel.startswith(f"s{s + 1} "):
                    continue
                ov = voxel_overlay(f, exaggerate=k, show_invalid=bool(w.invalid_box.value))
                if len(ov["points"]):
                    want[f"/overlays/voxels/s{s + 1}"] = ("points", ov["points"], ov["colors"], 0.12 * ov["scale"])
                if len(ov["segments"]):
                    want[f"/overlays/voxels/s{s + 1}_motion"] = ("lines", ov["segments"], ov["segment_colors"])
                lo, hi = ov["range_mm"]
                colour = f"motion {lo:.2f}–{hi:.2f} mm (viridis)" if hi > lo else f"all move {hi:.2f} mm"
                notes.append(
                    f"s{s + 1} = {ov['scale']:.3g} m: {ov['valid']} valid of {ov['occupied']} voxels, "
                    f"{ov['moving']} moving; {colour}"
                )
        return want, notes

    def _draw_overlays(self, want: dict[str, tuple]) -> None:
        """Remove the overlays not in ``want`` and (re)draw those in it (see :meth:`_overlay_specs`)."""
        sc = self.server.scene
        for name in [n for n in self._overlay_handles if n not in want]:
            self._overlay_handles.pop(name).remove()
        for name, spec in want.items():
            if spec[0] == "lines":
                self._overlay_handles[name] = sc.add_line_segments(
                    name, spec[1], spec[2], thickness=2.0, thickness_units="screen"
                )
            else:
                self._overlay_handles[name] = sc.add_point_cloud(
                    name, spec[1], spec[2], point_size=spec[3], point_shape="rounded", point_shading="flat"
                )

    def _update_motion_vectors(self, frame: HistoryFrame | None) -> None:
        p = self.player
        on = bool(self.panel.mv_box.value)
        self.panel.mv_image.visible = on
        if not on or frame is None:
            return
        c = list(p.train.names).index(self.panel.mv_dd.value.partition(" ")[2])
        key = (frame, c)
        if key == self._mv_key:
            return
        self._mv_key = key
        if frame.motions is None or c >= len(frame.motions):
            img = np.full((60, 200, 3), 235, np.uint8)
            put_label(img, "I-frame: no vectors")
        else:
            under, _ = self._mv_renderer.render(frame, p.train[c])
            img = motion_vector_image(
                frame.motions[c],
                under,
                title=f"train {p.train.names[c]}, frame {frame.index}: {frame.motions[c].num_blocks} blocks",
            )
        self.panel.mv_image.image = img

    # ------------------------------------------------------------------ shutdown
    def stop(self, timeout: float = 60.0) -> list[str]:
        """Stop the render threads, then the panel thread, then the server (idempotent), each waited for: a render in
        flight finishes first (on the CPU a full-resolution one may take seconds), so that no thread is left running
        native code when the process exits (that aborted it with "terminate called without an active exception").
        Returns the names of the threads still alive after ``timeout`` seconds (none in the normal case)."""
        if self._stopping:
            return []
        self._stopping = True
        self._dirty.set()
        with self._views_lock:
            views = list(self._views.values())
            self._views.clear()
        for v in views:
            v.running = False
            v.wake.set()
        end = time.monotonic() + timeout
        for v in views:
            v.join(max(0.0, end - time.monotonic()))
        self._ui.join(max(0.0, end - time.monotonic()))
        left = [t.name for t in (*views, self._ui) if t.is_alive()]
        with contextlib.redirect_stdout(io.StringIO()):  # and "(viser) Server stopped"
            self.server.stop()
        return left
