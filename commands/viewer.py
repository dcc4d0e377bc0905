"""The browser side of `freecloth view`, on viser (its web client ships inside the wheel: nothing is fetched at run
time): `Viewer` serves a `commands.view_data.ViewData` with a GUI (split, frame slider, play, layer toggles, colours,
layout, point size); `export_html` records frames into one self-contained HTML file (viser's embedded playback: a
time bar that plays the frames, and a scene-tree panel that toggles layers) that opens offline without a server.

Frame changes are coalesced: GUI callbacks only record what is wanted and wake one render thread, which reads the
newest request, updates the point clouds in place (points and colours in one atomic message group) and flushes, so
dragging the slider never queues stale frames.
"""

from __future__ import annotations

import contextlib
import io
import math
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from commands.view_data import (
    COLOR_MODES,
    LAYER_TITLES,
    LAYOUTS,
    LEGENDS,
    ViewData,
    column_spacing,
    layer_colors,
    layer_offsets,
    next_in_sequence,
)
from pipeline.io import atomic_write_text
from pipeline.progress import counted_progress
from pipeline.readers import LABEL_COLORS

HOST = "127.0.0.1"
POINT_SIZE = 0.008  # metres: about the spacing of 40k points on a body
FOV_DEG = 50.0


@dataclass(frozen=True)
class ViewState:
    """What the scene should show."""

    split: str
    index: int
    visible: tuple[str, ...]
    colors: str = "labels"
    layout: str = "side-by-side"
    point_size: float = POINT_SIZE


def _make_server(port: int) -> Any:
    import viser

    with contextlib.redirect_stdout(io.StringIO()):  # its address banner: the command prints its own line
        return viser.ViserServer(host=HOST, port=port, label="freecloth", verbose=False)


def _stop_server(server: Any) -> None:
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints "Server stopped" from its thread
        server.stop()


class Scene:
    """The point-cloud nodes of a viser server, one per layer, updated in place to show a `ViewState`."""

    def __init__(self, server: Any, data: ViewData, first: ViewState, panel: bool = True) -> None:
        """panel: the page has the GUI panel on its right (a served viewer; an export has none)."""
        self.server, self.data, self.panel = server, data, panel
        self.nodes: dict[str, Any] = {}
        self.shown: dict[str, tuple[str, int, str]] = {}  # layer -> (split, index, colour mode) its node holds
        server.scene.set_up_direction("+z" if data.up_axis == "z" else "+y")
        scan = data.read(first.split, first.index)["scan"].points
        self.spacing = column_spacing(scan, data.up_axis)
        self.centre = (scan.min(0) + scan.max(0)) / 2.0
        self.height = float(np.ptp(scan[:, 2 if data.up_axis == "z" else 1]))
        self.state: ViewState | None = None
        self.frame_camera(first)

    def frame_camera(self, state: ViewState) -> None:
        """Initial camera for new clients: in front of the body (anny faces -y, SMPL-X +z), fitting a column for every
        layer (served: toggling one on later still fits) or every visible one (export)."""
        cols = len(self.data.layers if self.panel else state.visible) if state.layout == "side-by-side" else 1
        width = cols * self.spacing
        d = 1.1 * max(self.height, width / 1.45) / (2.0 * math.tan(math.radians(FOV_DEG) / 2.0)) + 0.3 * self.spacing
        c = self.centre.astype(np.float64) + np.array([0.25 * self.spacing * self.panel, 0.0, 0.0])  # panel: right
        if self.data.up_axis == "z":
            pos, up = c + np.array([0.0, -d, 0.1 * self.height]), (0.0, 0.0, 1.0)
        else:
            pos, up = c + np.array([0.0, 0.1 * self.height, d]), (0.0, 1.0, 0.0)
        cam = self.server.initial_camera
        cam.fov = math.radians(FOV_DEG)
        cam.look_at = tuple(c)
        cam.position = tuple(pos)
        cam.up = up

    def show(self, state: ViewState) -> None:
        """Bring every node up to `state` (reads and colours only the visible layers that changed)."""
        frame = self.data.read(state.split, state.index)
        offsets = layer_offsets(state.visible, state.layout, self.spacing)
        with self.server.atomic():
            for name in self.data.layers:
                want = (state.split, state.index, state.colors)
                visible = name in state.visible
                node = self.nodes.get(name)
                if visible and self.shown.get(name) != want:
                    layer = frame[name]
                    colors = layer_colors(layer, state.colors)
                    if node is None or len(node.points) != len(layer.points):
                        if node is not None:
                            node.remove()
                        node = self.server.scene.add_point_cloud(
                            f"/{name}", layer.points, colors, point_size=state.point_size, point_shape="rounded"
                        )
                        self.nodes[name] = node
                    else:
                        node.points = layer.points
                        node.colors = colors
                    self.shown[name] = want
                if node is None:
                    continue
                node.visible = visible
                if visible:
                    node.position = tuple(float(v) for v in offsets[name])
                    node.point_size = state.point_size
        self.server.flush()
        self.state = state


class Viewer:
    """A running viewer: a viser server on 127.0.0.1 with the freecloth GUI. `url`; `stop()`.

    `renders` counts completed scene updates and `shown` is the last `ViewState` on screen (for tests and
    benchmarks); `last_update_s` is how long the last update took on the server (read, colour, send); `error` the
    last update that failed (also shown in the panel and on stderr)."""

    def __init__(
        self,
        data: ViewData,
        split: str,
        frame: int = 0,
        port: int = 8080,
        layout: str = "side-by-side",
        colors: str = "labels",
        visible: Iterable[str] | None = None,
    ) -> None:
        self.data = data
        default = ("scan", "prediction") if "prediction" in data.layers else ("scan", "body")
        vis = tuple(v for v in data.layers if v in (tuple(visible) if visible is not None else default))
        self._want = ViewState(data.check_split(split), int(frame), vis, colors, layout)
        self.server = _make_server(port)
        self.scene = Scene(self.server, data, self._want)
        self.renders = 0
        self.shown: ViewState | None = None
        self.last_update_s = 0.0
        self.error: str | None = None
        self._cv = threading.Condition()
        self._dirty = True
        self._closing = False
        self._playing = threading.Event()
        self._play_lock = threading.Lock()  # a pause never races a step already decided
        self._build_gui()
        self._render_thread = threading.Thread(target=self._render_loop, name="freecloth-view-render", daemon=True)
        self._render_thread.start()
        self._play_thread = threading.Thread(target=self._play_loop, name="freecloth-view-play", daemon=True)
        self._play_thread.start()

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.server.get_port()}/"

    # ------------------------------------------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        import viser

        gui, st = self.server.gui, self._want
        n = len(self.data.frame_ids(st.split))
        self.split_in = gui.add_dropdown("split", tuple(self.data.splits), initial_value=st.split)
        self.frame_in = gui.add_slider("frame", 0, max(n - 1, 1), 1, st.index, disabled=n < 2)
        self.info = gui.add_markdown(self._info(st.split, st.index))
        self.play_in = gui.add_button("play", icon=viser.Icon.PLAYER_PLAY, hint="play the frame's sequence")
        self.fps_in = gui.add_slider("fps", 1, 30, 1, 10)
        with gui.add_folder("layers"):
            self.layer_in = {
                name: gui.add_checkbox(LAYER_TITLES[name], name in st.visible) for name in self.data.layers
            }
        self.colors_in = gui.add_dropdown("colours", COLOR_MODES, initial_value=st.colors)
        self.layout_in = gui.add_dropdown("layout", LAYOUTS, initial_value=st.layout)
        self.size_in = gui.add_slider("point size (mm)", 2.0, 20.0, 0.5, st.point_size * 1000.0)
        gui.add_markdown(self._legend())

        self.split_in.on_update(lambda _: self._on_split())
        self.frame_in.on_update(lambda _: self._set(index=min(int(self.frame_in.value), self._n_frames() - 1)))
        self.play_in.on_click(lambda _: self._toggle_play())
        for box in self.layer_in.values():
            box.on_update(lambda _: self._set(visible=tuple(k for k, b in self.layer_in.items() if b.value)))
        self.colors_in.on_update(lambda _: self._set(colors=str(self.colors_in.value)))
        self.layout_in.on_update(lambda _: self._set(layout=str(self.layout_in.value)))
        self.size_in.on_update(lambda _: self._set(point_size=float(self.size_in.value) / 1000.0))

    def _n_frames(self) -> int:
        return len(self.data.frame_ids(self._want.split))

    def _info(self, split: str, i: int) -> str:
        ids, seqs = self.data.frame_ids(split), self.data.sequences(split)
        return f"**{self.data.subject}** · {split} {i + 1}/{len(ids)} · frame {ids[i]} · `{seqs[i]}`"

    def _legend(self) -> str:
        def swatch(k: int) -> str:
            r, g, b = (int(v) for v in LABEL_COLORS[k])
            return f'<span style="color:rgb({r},{g},{b})">■</span>'

        rows = [
            f"{LAYER_TITLES[n]}: " + ", ".join(f"{swatch(k)} {t}" for k, t in enumerate(LEGENDS[n]))
            for n in self.data.layers
        ]
        return "  \n".join([*rows, "normals: RGB = (n + 1) / 2"])

    def _on_split(self) -> None:
        split = str(self.split_in.value)
        n = len(self.data.frame_ids(split))
        self._set(split=split, index=0)
        self.frame_in.max = max(n - 1, 1)
        self.frame_in.disabled = n < 2
        self.frame_in.value = 0

    def _toggle_play(self) -> None:
        with self._play_lock:  # after a pause returns, no further step is requested
            if self._playing.is_set():
                self._playing.clear()
                self.play_in.label, self.play_in.icon = "play", "player-play"
            else:
                self._playing.set()
                self.play_in.label, self.play_in.icon = "pause", "player-pause"

    def _play_loop(self) -> None:
        while not self._closing:
            if not self._playing.wait(timeout=0.2):
                continue
            time.sleep(1.0 / max(float(self.fps_in.value), 1.0))
            with self._play_lock:
                if self._playing.is_set() and not self._closing:
                    nxt = next_in_sequence(self.data.sequences(self._want.split), self._want.index)
                    self.frame_in.value = nxt  # runs the slider's callback: one code path for both

    # -------------------------------------------------------------------------------------------------- render

    def _set(self, **change: Any) -> None:
        with self._cv:
            want = replace(self._want, **change)
            if want == self._want:  # an echo of the current view (a client re-sending a value) is not a new frame
                return
            self._want, self._dirty = want, True
            self._cv.notify()

    def request(self, **change: Any) -> None:
        """Ask for a new view (split, index, visible, colors, layout, point_size), as the GUI does."""
        self._set(**change)

    def wait_rendered(self, state: ViewState | None = None, timeout: float = 30.0) -> bool:
        """Block until the scene shows `state` (default: the newest request)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            target = state or self._want
            while self.shown != target:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def _render_loop(self) -> None:
        while True:
            with self._cv:
                while not self._dirty and not self._closing:
                    self._cv.wait()
                if self._closing:
                    return
                state, self._dirty = self._want, False
            t0 = time.perf_counter()
            try:
                self.scene.show(state)
                self.info.content = self._info(state.split, state.index)
            except Exception as e:  # a bad frame must not kill the viewer: say so in the panel and on stderr
                self.error = f"{type(e).__name__}: {e}"
                print(f"freecloth view: {self.error}", file=sys.stderr)
                self.info.content = f"**error** {self.error}"
            with self._cv:
                self.last_update_s = time.perf_counter() - t0
                self.shown, self.renders = state, self.renders + 1
                self._cv.notify_all()

    def stop(self) -> None:
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._playing.clear()
        self._render_thread.join(timeout=10)
        self._play_thread.join(timeout=2)
        _stop_server(self.server)


# ---------------------------------------------------------------------------------------------------------- export


def export_html(
    data: ViewData,
    split: str,
    path: Path,
    indices: Iterable[int],
    layout: str = "side-by-side",
    colors: str = "labels",
    visible: Iterable[str] | None = None,
    fps: float = 5.0,
    console: Any | None = None,
) -> Path:
    """Record the frames `indices` of `split` (one every 1 / fps s) into a self-contained HTML file (the viser client,
    the scene and its playback bar in one file; no server, nothing fetched). Returns `path`, written atomically."""

    idx = list(indices)
    default = ("scan", "prediction") if "prediction" in data.layers else ("scan", "body")
    vis = tuple(v for v in data.layers if v in (tuple(visible) if visible is not None else default))
    first = ViewState(split, idx[0], vis, colors, layout)
    server = _make_server(0)
    try:
        scene = Scene(server, data, first, panel=False)
        scene.show(first)
        rec = server.get_scene_serializer()
        progress = counted_progress(f"[bold]export[/bold] {data.subject} {split}", console)
        with progress:
            task = progress.add_task("export", total=len(idx))
            progress.advance(task)
            for i in idx[1:]:
                rec.insert_sleep(1.0 / fps)
                scene.show(replace(first, index=i))
                progress.advance(task)
        if len(idx) > 1:
            rec.insert_sleep(1.0 / fps)
        html = rec.as_html()
    finally:
        _stop_server(server)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, html)
    return path
