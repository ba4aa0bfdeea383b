"""Pictures for worlds, trajectories and depth images (matplotlib, Agg backend: no display needed).

- ``plot_world``: a top-down map of a world (every solid kind to scale, the flight area, start, goal or goal
  circle), optionally with flown trajectories whose ends are marked by their outcome; a world with boxes,
  ellipsoids or raised cylinders also gets a side view (x-z) with the heights and the raised parts.
- ``save_depth_png`` / ``save_depth_pair_png``: a depth image in metres, colour-mapped (near = bright),
  nearest-neighbour upscaled so that an 80x100 image is readable, with a colourbar in metres.

Every function writes a PNG (parent folders are created) and returns its path; an unwritable path raises
OSError.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")  # before pyplot: the package never opens windows

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Ellipse, Patch, Polygon, Rectangle  # noqa: E402

__all__ = ["plot_world", "plot_evaluation", "save_depth_png", "save_depth_pair_png", "OUTCOME_MARKERS", "DEPTH_CMAP"]

DPI = 150
DEPTH_CMAP = "viridis_r"  # reversed: small depth (near) is bright yellow, far is dark blue

# End-of-trajectory marker per outcome label (the names of dprl_flight.sim.env.END_REASONS); other labels: "o".
OUTCOME_MARKERS: dict[str, dict[str, Any]] = {
    "success": {"marker": "*", "color": "tab:green", "markersize": 12},
    "crash": {"marker": "X", "color": "tab:red", "markersize": 9},
    "out_of_area": {"marker": "^", "color": "tab:orange", "markersize": 9},
    "timeout": {"marker": "s", "color": "tab:gray", "markersize": 8},
}
_OTHER_MARKER = {"marker": "o", "color": "black", "markersize": 7}


def _prepare(path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _save(fig, path: Path, dpi: int = DPI) -> Path:
    try:
        fig.savefig(path, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return path


def _split_trajectory(item: Any) -> tuple[np.ndarray, str | None]:
    if isinstance(item, tuple) and len(item) == 2 and (item[1] is None or isinstance(item[1], str)):
        arr, label = item
    else:
        arr, label = item, None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2 or arr.shape[0] == 0:
        raise ValueError(f"a trajectory must have shape (T, 3) (or (T, 2)) with T >= 1, got {arr.shape}")
    return arr, label


# The solid kinds' colours (top-down and side view); a raised solid (base above the ground: a branch, a lintel, a
# deck) is drawn lighter and hatched, so that what can be flown under stands out.
_CYL_FACE, _CYL_EDGE = "#5d6d7e", "#2c3e50"
_BOX_FACE, _BOX_EDGE = "#a1887f", "#4e342e"
_ELL_FACE, _ELL_EDGE = "#66bb6a", "#1b5e20"
_RAISED = {"alpha": 0.55, "hatch": "////"}


def _box_corners(box: np.ndarray) -> np.ndarray:
    """(4, 2) footprint corners of a box row [x, y, sx, sy, yaw_deg, z0, z1]."""
    x, y, sx, sy, yaw = box[:5]
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    local = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [sx, sy]
    return np.column_stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]])


def _solid_rows(world) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    cyl = np.asarray(world.cylinders, dtype=np.float64).reshape(-1, 4)
    base = getattr(world, "cylinder_base", None)
    base = np.zeros(len(cyl)) if base is None else np.asarray(base, dtype=np.float64).reshape(-1)
    boxes = getattr(world, "boxes", None)
    boxes = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    ell = getattr(world, "ellipsoids", None)
    ell = np.zeros((0, 6)) if ell is None else np.asarray(ell, dtype=np.float64).reshape(-1, 6)
    return cyl, base, boxes, ell


def _collection(patches: list, face: str, edge: str, zorder: float, raised: bool = False) -> PatchCollection:
    style = dict(_RAISED) if raised else {}
    return PatchCollection(patches, facecolor=face, edgecolor=edge, linewidth=0.5, zorder=zorder, **style)


def _draw_top(ax, world) -> list[Any]:
    """The solids from above, to scale: ground cylinders as the plots always drew them, boxes as turned rectangles,
    raised cylinders and boxes lighter and hatched, ellipsoids (crowns, bushes) as translucent ellipses on top.
    Returns the legend handles (one per kind present; the cylinders' always)."""
    cyl, base, boxes, ell = _solid_rows(world)
    handles: list[Any] = []
    ground = base == 0.0
    if np.any(ground):
        ax.add_collection(_collection([Circle((x, y), r) for x, y, r, _ in cyl[ground]], _CYL_FACE, _CYL_EDGE, 2))
    handles.append(Patch(facecolor=_CYL_FACE, edgecolor=_CYL_EDGE, label=f"cylinders ({int(np.sum(ground))})"))
    if len(boxes):
        low = boxes[:, 5] == 0.0
        for sel, raised, z, label in ((low, False, 2.1, "boxes"), (~low, True, 2.3, "raised boxes")):
            if np.any(sel):
                ax.add_collection(_collection([Polygon(_box_corners(b)) for b in boxes[sel]], _BOX_FACE, _BOX_EDGE,
                                              z, raised))
                handles.append(Patch(facecolor=_BOX_FACE, edgecolor=_BOX_EDGE, label=f"{label} ({int(np.sum(sel))})",
                                     **(_RAISED if raised else {})))
    if np.any(~ground):
        ax.add_collection(_collection([Circle((x, y), r) for x, y, r, _ in cyl[~ground]], _CYL_FACE, _CYL_EDGE, 2.2,
                                      raised=True))
        handles.append(Patch(facecolor=_CYL_FACE, edgecolor=_CYL_EDGE, label=f"raised cylinders "
                                                                              f"({int(np.sum(~ground))})", **_RAISED))
    if len(ell):
        ax.add_collection(PatchCollection([Ellipse((e[0], e[1]), 2 * e[3], 2 * e[4]) for e in ell],
                                          facecolor=_ELL_FACE, edgecolor=_ELL_EDGE, linewidth=0.5, alpha=0.5,
                                          zorder=2.4))
        handles.append(Patch(facecolor=_ELL_FACE, edgecolor=_ELL_EDGE, alpha=0.5, label=f"ellipsoids ({len(ell)})"))
    return handles


def _draw_side(ax, world, start: np.ndarray, xlim: tuple[float, float]) -> None:
    """The solids seen from the side (-y, looking along +y): x against z, every solid's x extent and z range, raised
    parts lighter and hatched; the flight area's floor and ceiling dashed and the start marked."""
    cyl, base, boxes, ell = _solid_rows(world)
    bounds = np.asarray(world.bounds, dtype=np.float64)
    for sel, raised, z in ((base == 0.0, False, 2), (base != 0.0, True, 2.2)):
        if np.any(sel):
            ax.add_collection(_collection([Rectangle((x - r, b), 2 * r, h - b) for (x, _, r, h), b
                                           in zip(cyl[sel], base[sel])], _CYL_FACE, _CYL_EDGE, z, raised))
    if len(boxes):
        low = boxes[:, 5] == 0.0
        for sel, raised, z in ((low, False, 2.1), (~low, True, 2.3)):
            if np.any(sel):
                spans = [(_box_corners(b)[:, 0].min(), _box_corners(b)[:, 0].max()) for b in boxes[sel]]
                ax.add_collection(_collection([Rectangle((x0, b[5]), x1 - x0, b[6] - b[5]) for (x0, x1), b
                                               in zip(spans, boxes[sel])], _BOX_FACE, _BOX_EDGE, z, raised))
    if len(ell):
        ax.add_collection(PatchCollection([Ellipse((e[0], e[2]), 2 * e[3], 2 * e[5]) for e in ell],
                                          facecolor=_ELL_FACE, edgecolor=_ELL_EDGE, linewidth=0.5, alpha=0.5,
                                          zorder=2.4))
    for z in bounds[2]:
        ax.axhline(z, color="black", linestyle="--", linewidth=0.8, zorder=1)
    ax.plot(start[0], start[2], marker="^", color="tab:blue", markeredgecolor="black", markersize=8,
            linestyle="none", zorder=5)
    tops = [bounds[2, 1], start[2]] + list(cyl[:, 3]) + list(boxes[:, 6]) + list(ell[:, 2] + ell[:, 5])
    ax.set_xlim(*xlim)
    ax.set_ylim(0.0, 1.05 * max(tops))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.set_title("side view (x-z; raised parts hatched; dashed: the flight area's floor and ceiling)", fontsize=8)


def plot_world(
    world,
    path: str | os.PathLike,
    trajectories: Sequence[Any] | None = None,
    goal: Sequence[float] | None = None,
    goal_circle_radius: float = 65.0,
    title: str | None = None,
    side_view: bool | None = None,
) -> Path:
    """Draw `world` (a dprl_flight.sim.world.World) from above into the PNG `path`; returns the path.

    Shown: the solids to scale (equal aspect, metres): cylinders as filled circles, boxes as turned rectangles,
    raised cylinders and boxes lighter and hatched, ellipsoids as translucent ellipses; the flight-area bounds, the
    start (a triangle), the goal circle (dashed, radius `goal_circle_radius`) when the world has no fixed goal, and
    a star at the world's fixed goal or at `goal` (e.g. the goal sampled for one episode). The legend counts each
    kind.

    `side_view`: also a panel below, x against z (heights, and what can be flown under); None (the default): only
    for a world with boxes, ellipsoids or raised cylinders, so a cylinder world's picture is what it always was.

    `trajectories`: a list whose items are either an array (T, 3) of positions (x, y, z; only x, y are drawn) or a
    tuple (array, outcome) where outcome is "success", "crash", "out_of_area", "timeout" (or any other string,
    drawn with a dot; None: no end marker). Each trajectory is a coloured line; its end is marked by its outcome
    and the legend counts the trajectories per outcome.
    """
    path = _prepare(path)
    bounds = np.asarray(world.bounds, dtype=np.float64)
    start = np.asarray(world.start, dtype=np.float64)
    if side_view is None:
        side_view = bool(getattr(world, "has_extra_solids", False))

    if side_view:
        fig, (ax, side) = plt.subplots(2, 1, figsize=(6.4, 8.8), gridspec_kw={"height_ratios": [3.0, 1.0]})
    else:
        fig, ax = plt.subplots(figsize=(6.4, 6.4))
    handles: list[Any] = _draw_top(ax, world)

    (x0, x1), (y0, y1) = bounds[0], bounds[1]
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="black", linewidth=1.2, zorder=1))
    handles.append(Line2D([], [], color="black", linewidth=1.2,
                          label=f"flight area (z {bounds[2, 0]:g}..{bounds[2, 1]:g} m)"))

    extent = [x0, x1, y0, y1]
    if world.goal is None:
        ax.add_patch(Circle((0.0, 0.0), goal_circle_radius, fill=False, linestyle="--", edgecolor="tab:purple",
                            linewidth=1.2, zorder=1))
        handles.append(Line2D([], [], color="tab:purple", linestyle="--",
                              label=f"goal circle (r {goal_circle_radius:g} m)"))
        extent += [-goal_circle_radius, goal_circle_radius, -goal_circle_radius, goal_circle_radius]

    stars = []
    if world.goal is not None:
        stars.append(np.asarray(world.goal, dtype=np.float64))
    if goal is not None:
        g = np.asarray(goal, dtype=np.float64)
        if not stars or not np.allclose(stars[0][:2], g[:2]):
            stars.append(g)
    for g in stars:
        ax.plot(g[0], g[1], marker="*", color="gold", markeredgecolor="black", markersize=16, linestyle="none",
                zorder=5)
        extent += [g[0], g[0], g[1], g[1]]
    if stars:
        handles.append(Line2D([], [], marker="*", color="gold", markeredgecolor="black", markersize=12,
                              linestyle="none", label="goal"))

    ax.plot(start[0], start[1], marker="^", color="tab:blue", markeredgecolor="black", markersize=10,
            linestyle="none", zorder=5)
    handles.append(Line2D([], [], marker="^", color="tab:blue", markeredgecolor="black", markersize=9,
                          linestyle="none", label="start"))

    counts: dict[str, int] = {}
    colours = plt.get_cmap("tab10")
    for k, item in enumerate(trajectories or []):
        arr, label = _split_trajectory(item)
        ax.plot(arr[:, 0], arr[:, 1], color=colours(k % 10), linewidth=1.0, alpha=0.9, zorder=3)
        extent += [arr[:, 0].min(), arr[:, 0].max(), arr[:, 1].min(), arr[:, 1].max()]
        if label is not None:
            style = OUTCOME_MARKERS.get(label, _OTHER_MARKER)
            ax.plot(arr[-1, 0], arr[-1, 1], linestyle="none", markeredgecolor="black", zorder=6, **style)
            counts[label] = counts.get(label, 0) + 1
    if trajectories and not counts:
        handles.append(Line2D([], [], color=colours(0), label=f"trajectories ({len(trajectories)})"))
    for label, n in counts.items():
        style = OUTCOME_MARKERS.get(label, _OTHER_MARKER)
        handles.append(Line2D([], [], linestyle="none", markeredgecolor="black", label=f"{label} ({n})", **style))

    xs, ys = extent[0::4] + extent[1::4], extent[2::4] + extent[3::4]
    margin = 0.04 * max(max(xs) - min(xs), max(ys) - min(ys))
    ax.set_xlim(min(xs) - margin, max(xs) + margin)
    ax.set_ylim(min(ys) - margin, max(ys) + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.set_title(title if title is not None else (world.name or "world"))
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.9)
    if side_view:
        _draw_side(side, world, start, ax.get_xlim())
    fig.tight_layout()
    return _save(fig, path)


def _upscaled(depth_m: np.ndarray, upscale: int) -> np.ndarray:
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.ndim != 2:
        raise ValueError(f"a depth image must have shape (H, W), got {depth.shape}")
    if int(upscale) < 1:
        raise ValueError(f"upscale must be >= 1, got {upscale}")
    up = int(upscale)
    return np.repeat(np.repeat(depth, up, axis=0), up, axis=1)


def _depth_axes(ax, img: np.ndarray, max_range: float, title: str | None):
    im = ax.imshow(img, cmap=DEPTH_CMAP, vmin=0.0, vmax=max_range, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return im


def save_depth_png(depth_m: np.ndarray, path: str | os.PathLike, max_range: float = 50.0, upscale: int = 4,
                   title: str | None = None) -> Path:
    """One depth image (H, W) in metres -> PNG: near bright, `upscale` x nearest-neighbour, colourbar in metres."""
    path = _prepare(path)
    img = _upscaled(depth_m, upscale)
    h, w = img.shape
    fig, ax = plt.subplots(figsize=(w / DPI + 1.3, h / DPI + (0.55 if title else 0.3)))
    im = _depth_axes(ax, img, max_range, title)
    fig.colorbar(im, ax=ax, label="depth (m)", fraction=0.06, pad=0.03)
    fig.tight_layout()
    return _save(fig, path)


def save_depth_pair_png(clean_m: np.ndarray, noisy_m: np.ndarray, path: str | os.PathLike, max_range: float = 50.0,
                        upscale: int = 4, titles: tuple[str, str] = ("clean", "noisy")) -> Path:
    """Two depth images (H, W) in metres side by side (clean | noisy) with one shared colourbar in metres."""
    path = _prepare(path)
    left, right = _upscaled(clean_m, upscale), _upscaled(noisy_m, upscale)
    h, w = left.shape
    fig, axes = plt.subplots(1, 2, figsize=(2 * w / DPI + 1.4, h / DPI + 0.45), layout="constrained")
    im = _depth_axes(axes[0], left, max_range, titles[0])
    _depth_axes(axes[1], right, max_range, titles[1])
    fig.colorbar(im, ax=list(axes), label="depth (m)", fraction=0.05, pad=0.02)
    return _save(fig, path)


def _read_eval_csv(path: Path) -> dict[str, np.ndarray]:
    import csv

    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no evaluation rows yet")
    cols = {}
    for key in rows[0]:
        try:
            cols[key] = np.array([float(r[key]) if r[key] not in ("", None) else np.nan for r in rows])
        except ValueError:
            continue
    return cols


def learning_curves(runs, which: str = "heldout", averaged: bool = False) -> list[dict]:
    """What plot_learning_curves draws, per run (and, with `averaged`, per run's averaged actor: the eval.csv ema_*
    columns): label, style, steps, and for `sr` (%) and `aer` the mean, min and max over its seeds."""
    out = []
    for run in map(Path, runs):
        seeds = sorted(p for p in run.glob("seed*") if (p / "eval.csv").exists())
        curves = []
        for src in seeds or [run]:
            if not (src / "eval.csv").exists():
                raise ValueError(f"{src}: no eval.csv (not a training run folder?)")
            curves.append(_read_eval_csv(src / "eval.csv"))
        label = run.name + (f" ({len(seeds)} seeds)" if seeds else "")
        n = min(len(c["step"]) for c in curves)
        for prefix, suffix, style in (("", "", "-"),) + ((("ema_", ", averaged actor", "--"),) if averaged else ()):
            entry = {"run": str(run), "label": label + suffix, "style": style, "step": curves[0]["step"][:n]}
            for metric, scale in (("sr", 100.0), ("aer", 1.0)):
                key = f"{prefix}{which}_{metric}"
                if not all(key in c for c in curves):
                    raise ValueError(f"{run}: eval.csv has no column {key}"
                                     + (" (trained without train.actor_ema)" if prefix else ""))
                values = np.stack([c[key][:n] for c in curves]) * scale
                entry[metric] = {"mean": np.nanmean(values, axis=0), "min": np.nanmin(values, axis=0),
                                 "max": np.nanmax(values, axis=0), "seeds": len(curves)}
            out.append(entry)
    return out


def plot_learning_curves(runs, path, which: str = "heldout", averaged: bool = False) -> Path:
    """SR and AER against env steps, one line per run; a folder of seed*/ runs is drawn as the mean over seeds with
    a min-max band (like the paper's figures). `which`: the `heldout` or the `train` evaluation set; `averaged`:
    also each run's averaged actor (train.actor_ema), dashed."""
    path = Path(path)
    curves = learning_curves(runs, which, averaged)  # before the figure: a bad run folder leaves no file
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = {}  # a run's averaged actor in its actor's colour
    for c in curves:
        for ax, metric in ((axes[0], "sr"), (axes[1], "aer")):
            m = c[metric]
            line, = ax.plot(c["step"], m["mean"], c["style"], label=c["label"], color=colors.get(c["run"]))
            colors.setdefault(c["run"], line.get_color())
            if m["seeds"] > 1:
                ax.fill_between(c["step"], m["min"], m["max"], alpha=0.2, color=line.get_color())
    axes[0].set_ylabel("success rate (%)")
    axes[0].set_ylim(-2, 102)
    axes[1].set_ylabel("average episode reward")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"deterministic evaluation on the {which} worlds")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_evaluation(worlds, episodes: list[dict], path: str | os.PathLike, title: str = "", dt: float = 0.1) -> Path:
    """dprl-eval's figure, as the paper draws its Figure 8: top-down, obstacles to scale, the episodes of the first
    world (successes blue, failures red with the failure point marked), and altitude and speed over time of every
    episode. `episodes`: run_episodes' records (trajectory (T, 3), speeds (T-1,), end, world)."""
    path = _prepare(path)
    world = worlds[0]
    fig = plt.figure(figsize=(12, 6))
    ax = fig.add_subplot(1, 2, 1)
    alt, spd = fig.add_subplot(2, 2, 2), fig.add_subplot(2, 2, 4)
    cyl = np.asarray(world.cylinders, dtype=np.float64).reshape(-1, 4)
    if getattr(world, "has_extra_solids", False):
        _draw_top(ax, world)  # boxes, ellipsoids, raised cylinders too (no legend: the outcomes' is kept)
    elif len(cyl):
        ax.add_collection(PatchCollection([Circle((x, y), r) for x, y, r, _ in cyl], facecolor="#5d6d7e",
                                          edgecolor="#2c3e50", linewidth=0.5, zorder=2))
    b = np.asarray(world.bounds, dtype=np.float64)
    ax.add_patch(Rectangle((b[0, 0], b[1, 0]), b[0, 1] - b[0, 0], b[1, 1] - b[1, 0], fill=False, zorder=1))
    # failures drawn last, on top
    episodes = sorted(episodes, key=lambda e: e["end"] != "success")
    shown = [e for e in episodes if e["world"] == 0]
    for e in episodes:
        ok = e["end"] == "success"
        colour = "tab:blue" if ok else "tab:red"
        t = np.arange(len(e["trajectory"])) * dt
        alt.plot(t, e["trajectory"][:, 2], color=colour, lw=0.6, alpha=0.5)
        spd.plot(t[1:], e["speeds"], color=colour, lw=0.6, alpha=0.5)
    for e in shown:
        ok = e["end"] == "success"
        tr = e["trajectory"]
        ax.plot(tr[:, 0], tr[:, 1], color="tab:blue" if ok else "tab:red", lw=1.0, alpha=0.9, zorder=3)
        if not ok:
            ax.plot(tr[-1, 0], tr[-1, 1], marker="x", color="black", markersize=8, mew=2, zorder=4)
    s = np.asarray(world.start, dtype=np.float64)
    ax.plot(s[0], s[1], marker="^", color="tab:blue", markeredgecolor="black", markersize=10, zorder=5)
    n_ok = sum(e["end"] == "success" for e in shown)
    ax.legend(handles=[Line2D([], [], color="tab:blue", label=f"success ({n_ok})"),
                       Line2D([], [], color="tab:red", label=f"failure ({len(shown) - n_ok})"),
                       Line2D([], [], marker="x", color="black", linestyle="none", mew=2, label="failure point")],
              loc="upper left", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlim(b[0, 0], b[0, 1])
    ax.set_ylim(b[1, 0], b[1, 1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title((world.name or "world 0") + (f" (1 of {len(worlds)} worlds shown)" if len(worlds) > 1 else ""),
                 fontsize=10)
    alt.set_ylabel("altitude (m)")
    spd.set_ylabel("speed (m/s)")
    spd.set_xlabel("t (s)")
    for a in (ax, alt, spd):
        a.grid(alpha=0.3)
    alt.set_title(f"all {len(episodes)} episodes (blue: success, red: failure)", fontsize=10)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path, dpi=80)  # hundreds of thin lines: a lower resolution keeps the file small
