"""Headless renders with matplotlib (Agg): input points beside / over the captured body.

Orthographic side view (camera on -Y looking at +Y, Z up), triangles shaded by their normal
and drawn back to front; fast enough on the decimated mesh for 10 s of motion in well under a
minute on two cores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from primocap.errors import PrimocapError
from primocap.io.atomic import atomic_path


def _shade(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    light = np.array([0.3, -0.8, 0.5])
    light /= np.linalg.norm(light)
    k = np.clip(np.abs(n @ light), 0.15, 1.0)
    order = np.argsort(tri[:, :, 1].mean(1))[::-1]  # far (large y) first
    return order, k


def render_frames(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: list[np.ndarray | None] | None,
    out_dir: Path,
    size: int = 360,
    titles: list[str] | None = None,
) -> list[Path]:
    """Render T frames to ``out_dir/frame_00000.png`` ...; returns the paths.

    Args:
        vertices: (T, V, 3) metres; faces (F, 3); points: T clouds (N_t, 3) or None per frame.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    allv = vertices.reshape(-1, 3)
    lo, hi = allv.min(0) - 0.2, allv.max(0) + 0.2
    span = max(hi[0] - lo[0], hi[2] - lo[2])
    cx, cz = (lo[0] + hi[0]) / 2, (lo[2] + hi[2]) / 2
    paths = []
    dpi = 100
    for t in range(len(vertices)):
        fig, axes = plt.subplots(1, 2, figsize=(2 * size / dpi, size / dpi), dpi=dpi)
        for ax in axes:
            ax.set_xlim(cx - span / 2, cx + span / 2)
            ax.set_ylim(cz - span / 2, cz + span / 2)
            ax.set_aspect("equal")
            ax.axis("off")
        p = points[t] if points is not None else None
        if p is not None and len(p):
            axes[0].scatter(p[:, 0], p[:, 2], s=2, c="tab:blue")
        axes[0].set_title("input points" if p is not None else "(no input frame)", fontsize=9)
        tri = vertices[t][faces]
        order, k = _shade(tri)
        cols = np.stack([0.55 * k + 0.2, 0.75 * k + 0.1, 0.55 * k + 0.2, np.ones_like(k)], -1)
        axes[1].add_collection(PolyCollection(tri[order][:, :, [0, 2]], facecolors=cols[order], edgecolors="none"))
        if p is not None and len(p):
            axes[1].scatter(p[:, 0], p[:, 2], s=1.5, c="tab:blue", alpha=0.8)
        axes[1].set_title(titles[t] if titles else "captured body", fontsize=9)
        path = out_dir / f"frame_{t:05d}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths


def write_gif(frames: list[Path], out: Path, fps: float, force: bool = True) -> Path:
    from PIL import Image

    imgs = [Image.open(f).convert("P", palette=Image.Palette.ADAPTIVE) for f in frames]
    with atomic_path(out, force=force) as tmp:
        imgs[0].save(tmp, format="GIF", save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    return out


def write_mp4(frames: list[Path], out: Path, fps: float, force: bool = True) -> Path:
    """H.264 MP4 of the PNG ``frames`` (needs ``imageio-ffmpeg``: ``pip install 'primocap[video]'``)."""
    from PIL import Image

    try:
        import imageio_ffmpeg
    except ImportError:
        raise PrimocapError(
            "MP4 output needs imageio-ffmpeg: pip install 'primocap[video]' (or write a .gif)", out
        ) from None
    first = Image.open(frames[0]).convert("RGB")
    w, h = first.size
    w2, h2 = w - w % 2, h - h % 2  # yuv420p needs even sizes
    with atomic_path(out, force=force) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            (w2, h2),
            fps=float(fps),
            codec="libx264",
            pix_fmt_out="yuv420p",
            output_params=["-f", "mp4"],
            macro_block_size=1,
            ffmpeg_log_level="error",
        )
        writer.send(None)
        for f in frames:
            img = Image.open(f).convert("RGB").crop((0, 0, w2, h2))
            writer.send(np.ascontiguousarray(np.asarray(img)))
        writer.close()
    return out


def write_video(frames: list[Path], out: Path, fps: float, force: bool = True) -> Path:
    """A .gif or .mp4 (by the suffix of ``out``) of the PNG ``frames``."""
    suffix = Path(out).suffix.lower()
    if suffix == ".mp4":
        return write_mp4(frames, out, fps, force)
    if suffix == ".gif":
        return write_gif(frames, out, fps, force)
    raise PrimocapError("video output must end in .mp4 or .gif", out)


def plot_per_frame(t_in: np.ndarray, before: np.ndarray, after: np.ndarray, out: Path, force: bool = True) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(t_in, before, "o-", label=f"encoder initialisation (mean {np.mean(before):.1f} mm)")
    ax.plot(t_in, after, "o-", label=f"after optimisation (mean {np.mean(after):.1f} mm)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("Chamfer (mm)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(out, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return out
