"""Figures like the paper's: the agents' paths with the boundary (north up), ranges over time.

:func:`run_figure` draws in this process; :class:`hsurf.figure_process.FigureProcess` draws the
same figure, byte for byte, in a process of its own that imported matplotlib and laid out the
axes while the simulation ran (``hsurf run``). Both go through :func:`figure_axes` (what depends
on the scenario only) and :func:`draw_figure` (the data).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from common.files import save_with
from common.keys import FLOATER
from common.shapes import parse_shape
from hsurf.figure_process import tracks_of

# Fixed metadata keeps the PNG byte-identical from run to run.
_META = {"Software": "hsurf"}
_DPI = 110

# node -> "t", "x", "y": what the figure reads of a run's trajectory (tracks_of)
Tracks = dict[str, dict[str, np.ndarray]]
__all__ = ["Tracks", "draw_figure", "figure_axes", "run_figure", "tracks_of"]


def figure_axes(cfg: Any) -> tuple[Figure, Axes, Axes]:
    """The figure and its two axes with everything that does not depend on the run's data."""
    # A Figure on the Agg canvas, not pyplot: no GUI machinery to import (about 0.4 s of a
    # 3-agent run), and fixed margins instead of tight_layout (a second draw of everything).
    fig = Figure(figsize=(12, 5.2), dpi=_DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.055, right=0.985, bottom=0.1, top=0.87, wspace=0.16)
    ax_map, ax_r = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.4]})
    ax_map.set_aspect("equal")
    ax_map.set_xlabel("east y (m)")
    ax_map.set_ylabel("north x (m)")
    ax_map.grid(alpha=0.3)
    ax_r.set_xlabel("time (s)")
    ax_r.set_ylabel("true range to Floater (m)")
    ax_r.grid(alpha=0.3)
    return fig, ax_map, ax_r


def draw_figure(axes: tuple[Figure, Axes, Axes], cfg: Any, tracks: Tracks,
                run: dict[str, Any], path: Path) -> None:
    """Plot a run's ``tracks`` and ``run`` metrics on :func:`figure_axes` and save the PNG."""
    fig, ax_map, ax_r = axes
    shape = parse_shape(cfg.shape)
    fl = tracks[FLOATER]
    fx0 = float(fl["x"][0]) if len(fl["x"]) else 0.0
    fy0 = float(fl["y"][0]) if len(fl["y"]) else 0.0
    ox, oy = shape.outline(720)
    # North up: east (y) on the horizontal axis, north (x) on the vertical one.
    ax_map.plot(oy + fy0, ox + fx0, color="purple", lw=1.5, label=f"boundary {cfg.shape}")
    if len(fl["x"]):
        fx1, fy1 = float(fl["x"][-1]), float(fl["y"][-1])
        if math.hypot(fx1 - fx0, fy1 - fy0) > 1.0:  # a moving Floater: the boundary moved too
            ax_map.plot(oy + fy1, ox + fx1, color="purple", lw=1.0, ls="--",
                        label="boundary at the end")
        ax_map.plot(fl["y"], fl["x"], color="k", lw=1)
        ax_map.plot([fl["y"][-1]], [fl["x"][-1]], "k^", ms=8, label="Floater")
    names = sorted((n for n in tracks if n != FLOATER), key=lambda n: (len(n), n))
    for n in names:
        a = tracks[n]
        (line,) = ax_map.plot(a["y"], a["x"], lw=0.7, label=n)
        ax_map.plot([a["y"][0]], [a["x"][0]], "o", color=line.get_color(), ms=4)
        k = min(len(a["t"]), len(fl["t"]))
        r = np.hypot(a["x"][:k] - fl["x"][:k], a["y"][:k] - fl["y"][:k])
        ax_r.plot(a["t"][:k], r, lw=0.7, color=line.get_color(), label=n)
        th = np.arctan2(a["y"][:k] - fl["y"][:k], a["x"][:k] - fl["x"][:k]) % (2 * math.pi)
        if shape.name != "circle" and n == names[0]:
            ax_r.plot(a["t"][:k], shape.r_d_array(th), lw=0.6, ls=":", color="purple",
                      label=f"R_d(theta) of {n}")
    if shape.name == "circle":
        ax_r.axhline(shape.r_d(0.0), color="purple", lw=1.2, ls="--", label="R_d")
    ax_map.legend(fontsize=7, loc="upper right")
    ax_r.legend(fontsize=7, loc="lower right")
    summary = ", ".join(f"{k}={v:.3g}" for k, v in run.items()
                        if isinstance(v, float | int) and not isinstance(v, bool))
    fig.suptitle(f"{cfg.behaviour}, {cfg.agents} agent(s), {cfg.shape}, profile {cfg.profile}, "
                 f"seed {cfg.seed}\n{summary}", fontsize=10)
    save_with(path, lambda tmp: _save_png(fig, tmp))  # whole or not at all (common/files.py)


def _save_png(fig: Figure, path: Path) -> None:
    """The Agg canvas as an RGB PNG at zlib level 1: the pixels of ``savefig``'s RGBA PNG
    (the figure is opaque), half its encoding time (about 25 of 50 ms), about the same size."""
    from PIL import Image, PngImagePlugin

    fig.canvas.draw()
    info = PngImagePlugin.PngInfo()
    for k, v in _META.items():
        info.add_text(k, v)
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]  # type: ignore[attr-defined]  # Agg
    Image.fromarray(rgb).save(path, format="png", compress_level=1, pnginfo=info)


def run_figure(cfg: Any, rec: Any, metrics: dict[str, Any], path: Path) -> None:
    """A run's figure, drawn in this process."""
    draw_figure(figure_axes(cfg), cfg, tracks_of(rec), metrics["run"], path)
