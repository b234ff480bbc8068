"""Live browser viewer (viser, which serves its web client from its wheel): the body mesh and the
input points with a timeline scrubber, play/pause and adjustable playback rate.

    viewer = LiveViewer(times, vertices, faces, points, point_times, port=8080)
    viewer.serve(max_seconds=None)   # blocks; open http://localhost:8080

Shapes: ``times`` (T,) seconds; ``vertices`` (T, V, 3) metres, Z up; ``faces`` (F, 3);
``points`` a list of (N_i, 3) arrays at ``point_times`` (seconds), shown at the output frame
nearest in time (within half an output frame).
"""

from __future__ import annotations

import time

import numpy as np

from primocap.errors import PrimocapError

BODY_COLOUR = (214, 180, 150)
POINT_COLOUR = (30, 90, 220)


def points_for_frames(times: np.ndarray, point_times: np.ndarray | None, points: list | None) -> list[int | None]:
    """For each output time, the index of the input frame shown with it (None: no input frame
    within half an output frame)."""
    if points is None or point_times is None or len(point_times) == 0:
        return [None] * len(times)
    from primocap.data.motion import nearest_times

    pt, times = np.asarray(point_times, dtype=np.float64), np.asarray(times, dtype=np.float64)
    half = 0.5 * (float(np.median(np.diff(times))) if len(times) > 1 else np.inf)
    nearest = nearest_times(pt, times)
    return [int(k) if abs(pt[k] - t) <= half + 1e-9 else None for k, t in zip(nearest, times)]


class LiveViewer:
    """A viser server showing one motion; the GUI drives :meth:`show`."""

    def __init__(
        self,
        times,
        vertices,
        faces,
        points=None,
        point_times=None,
        host: str = "127.0.0.1",
        port: int = 8080,
        fps: float = 30.0,
        title: str = "primocap",
    ):
        try:
            import viser
        except ImportError:
            raise PrimocapError(
                "the live viewer needs viser: pip install 'primocap[viz]' (or use --html FILE)"
            ) from None
        self.times = np.asarray(times, dtype=np.float64)
        self.vertices = np.asarray(vertices, dtype=np.float32)
        if self.vertices.ndim != 3 or self.vertices.shape[0] != len(self.times) or len(self.times) == 0:
            raise PrimocapError(
                f"vertices must be (T, V, 3) with T = {len(self.times)} frames, got {self.vertices.shape}"
            )
        self.points = [np.asarray(p, dtype=np.float32) for p in points] if points is not None else None
        self.which = points_for_frames(self.times, point_times, self.points)
        try:
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        except OSError as e:
            raise PrimocapError(f"cannot serve on {host}:{port} ({e}); pass another --port") from None
        self.server.scene.set_up_direction("+z")
        self.mesh = self.server.scene.add_mesh_simple(
            "/body", self.vertices[0], np.asarray(faces, dtype=np.int32), color=BODY_COLOUR
        )
        self.cloud = None
        if self.points is not None:
            self.cloud = self.server.scene.add_point_cloud("/points", self._points(0), POINT_COLOUR, point_size=0.012)
        gui = self.server.gui
        gui.add_markdown(f"**{title}**: {len(self.times)} frames, {self.times[-1] - self.times[0]:.2f} s")
        self.slider = gui.add_slider("frame", 0, len(self.times) - 1, 1, 0)
        self.playing = gui.add_checkbox("playing", True)
        self.fps = gui.add_number("playback fps", float(fps), min=0.5, max=240.0, step=0.5)
        self.clock = gui.add_text("time (s)", f"{self.times[0]:.3f}", disabled=True)
        self.slider.on_update(lambda _event: self.show(int(self.slider.value)))
        self.frame = 0

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    def _points(self, k: int) -> np.ndarray:
        i = self.which[k]
        if i is None or len(self.points[i]) == 0:
            return np.zeros((0, 3), np.float32)
        return self.points[i]

    def show(self, k: int) -> None:
        """Display output frame ``k`` (body and its input points)."""
        k = int(np.clip(k, 0, len(self.times) - 1))
        self.frame = k
        self.mesh.vertices = self.vertices[k]
        if self.cloud is not None:
            self.cloud.points = self._points(k)
        self.clock.value = f"{self.times[k]:.3f}"

    def step(self) -> None:
        """Advance one frame if playing (wrapping at the end)."""
        if self.playing.value and len(self.times) > 1:
            self.slider.value = (int(self.slider.value) + 1) % len(self.times)

    def serve(self, max_seconds: float | None = None) -> None:
        """Play until interrupted (Ctrl-C) or for ``max_seconds``."""
        t0 = time.time()
        try:
            while max_seconds is None or time.time() - t0 < max_seconds:
                self.step()
                time.sleep(1.0 / max(float(self.fps.value), 0.5))
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        self.server.stop()
