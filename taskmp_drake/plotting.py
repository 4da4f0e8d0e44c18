"""Figures of the studies, drawn like the thesis's Figures 13-18 (matplotlib, object API).

Every function takes plain data (aggregated curves, integer images, arrays), draws one figure,
saves it as a PNG and returns the path. Nothing here fits a model or reads a run directory; the
studies (``taskmp_drake.study``) aggregate their result tables and call these functions.
Figures are ``matplotlib.figure.Figure`` objects drawn straight to a PNG canvas: no pyplot, no
backend is selected and no environment variable is touched, on import or ever.

A *curve* is a dict::

    {"label": str, "x": (n,) array, "mean": (n,) array, "std": (n,) array or None,
     "style": optional dict of matplotlib keyword arguments (color, linestyle, marker, ...)}

``std`` is the spread over trials and is drawn as error bars (the thesis's magnified panels show
error bars; the overview panels do not).

Inside :func:`draft` (``taskmp study --quick``) figures are drafts for a smoke run: the same
files, at 72 dpi, with fixed margins instead of ``tight_layout`` and no minor ticks or minor grid
on logarithmic axes -- about half the CPU of a figure. Outside it nothing differs.
"""

import contextlib
from pathlib import Path

import numpy as np
from taskmp_drake.fileio import atomic_write
from taskmp_drake.gate_registry import GATES

#: Fixed colours of what is not a gate (gates take theirs from ``gates.GATES``).
COLOURS = {
    "train": "tab:green",
    "test": "tab:red",
    "gating": "tab:red",
    "single": "tab:gray",
    "gmr": "tab:brown",
}


_DRAFT = []  # non-empty inside draft()
FULL_DPI, DRAFT_DPI = 110, 72


@contextlib.contextmanager
def draft():
    """Figures drawn inside the ``with`` block are drafts (see the module docstring)."""
    _DRAFT.append(True)
    try:
        yield
    finally:
        _DRAFT.pop()


def _layout(fig, rect=None):
    """``tight_layout`` (in ``rect``), or inside :func:`draft` fixed margins at a fraction of its
    cost (it measures every tick label)."""
    if not _DRAFT:
        fig.tight_layout(rect=rect)  # rect None: the whole figure (matplotlib's default)
        return
    bottom = 0.12 if rect is None else rect[1] + 0.08
    fig.subplots_adjust(left=0.1, right=0.97, bottom=bottom, top=0.86, wspace=0.35)


def colour(name):
    """One colour per method family in every figure: a registered gate's, else :data:`COLOURS`."""

    if name in GATES:
        return GATES[name].colour
    return COLOURS.get(name, "k")


def method_linestyle(method):
    """Line style of a single-TaskMP evaluation method (own gating solid, gates dashed/dotted)."""
    return {"gating": "-", "knn": "--", "best-pair": ":", "verified": "-."}.get(method, (0, (3, 1, 1, 1)))


def _figure(**kwargs):
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def _subplots(n, figsize):
    fig = _figure(figsize=figsize)
    axes = fig.subplots(1, n, squeeze=False)
    return fig, axes


def _check_curves(curves):
    if not isinstance(curves, (list, tuple)):
        raise TypeError(f"curves must be a list of dicts, got {type(curves).__name__}")
    out = []
    for i, c in enumerate(curves):
        if not isinstance(c, dict) or not {"label", "x", "mean"} <= set(c):
            raise ValueError(f"curves[{i}] must be a dict with 'label', 'x' and 'mean', got {c!r:.80}")
        x = np.asarray(c["x"], dtype=float)
        mean = np.asarray(c["mean"], dtype=float)
        std = None if c.get("std") is None else np.asarray(c["std"], dtype=float)
        if x.ndim != 1 or mean.shape != x.shape or (std is not None and std.shape != x.shape):
            raise ValueError(f"curves[{i}] ({c['label']!r}): x, mean and std must be 1-D of equal "
                             f"length, got {x.shape}, {mean.shape}, {None if std is None else std.shape}")
        out.append({"label": str(c["label"]), "x": x, "mean": mean, "std": std,
                    "style": dict(c.get("style") or {})})
    return out


def draw_curves(ax, curves, error_bars=True, x_min=None, log_y=True):
    """Draw curves (mean over trials, optional error bars of the std) on one axes.

    Parameters
    ----------
    ax : matplotlib Axes
    curves : list of dict
        See the module docstring.
    error_bars : bool
        Draw ``std`` as error bars where given.
    x_min : float, optional
        Only draw points with ``x >= x_min`` (the thesis's magnified panels).
    log_y : bool
        Logarithmic y axis (MSEs span orders of magnitude); switched off when a value is <= 0.
    """
    positive = True
    for c in _check_curves(curves):
        keep = np.ones(c["x"].shape, bool) if x_min is None else c["x"] >= x_min
        keep &= np.isfinite(c["mean"])
        if not np.any(keep):
            continue
        x, m = c["x"][keep], c["mean"][keep]
        positive &= bool(np.all(m > 0))
        style = {"marker": "o", "markersize": 3, "linewidth": 1.4, **c["style"]}
        if error_bars and c["std"] is not None:
            s = np.nan_to_num(c["std"][keep])
            ax.errorbar(x, m, yerr=s, capsize=2.5, label=c["label"], **style)
        else:
            ax.plot(x, m, label=c["label"], **style)
    if log_y and positive:
        ax.set_yscale("log")
    from matplotlib.ticker import MaxNLocator, NullLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # components, points: integers
    if _DRAFT:
        ax.yaxis.set_minor_locator(NullLocator())
        ax.grid(True, which="major", alpha=0.3)
    else:
        ax.grid(True, which="both", alpha=0.3)
    return ax


def _finish(fig, path):
    """Write the figure as PNG, drawing it once. Every figure is laid out by ``tight_layout``
    before this, so the canvas is saved as it is: ``bbox_inches="tight"``, or the placeholder
    layout engine ``tight_layout`` leaves behind, would make ``savefig`` draw it twice."""
    import io

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.set_layout_engine(None)  # the layout is fixed (default rc: no engine, one draw)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DRAFT_DPI if _DRAFT else FULL_DPI)
    atomic_write(path, buf.getvalue())
    return path


def figure_curves(path, panels, title=None, xlabel="number of mixture components",
                  ylabel="mean squared error", log_y=True):
    """One figure with one or more panels of curves (the common layout of Fig. 13-15, 17).

    Parameters
    ----------
    path : str or Path
        PNG file to write.
    panels : list of dict
        Each ``{"curves": [...], "title": str, "error_bars": bool, "x_min": float or None,
        "xlabel": str (optional), "ylabel": str (optional)}``.
    title : str, optional
        Figure title.
    log_y : bool

    Returns
    -------
    path : Path
    """
    if not isinstance(panels, (list, tuple)) or not panels:
        raise ValueError("panels must be a non-empty list of dicts")
    fig, axes = _subplots(len(panels), (5.6 * len(panels), 4.2))
    for ax, panel in zip(axes[0], panels):
        draw_curves(ax, panel["curves"], error_bars=panel.get("error_bars", True),
                    x_min=panel.get("x_min"), log_y=log_y)
        ax.set_xlabel(panel.get("xlabel", xlabel))
        ax.set_ylabel(panel.get("ylabel", ylabel))
        if panel.get("title"):
            ax.set_title(panel["title"], fontsize=10)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, framealpha=0.7)
    if title:
        fig.suptitle(title, fontsize=11)
    _layout(fig)
    return _finish(fig, path)


def figure_error_vs_components(path, curves, title, zoom_from=None):
    """Fig. 13 / 14: train and test error vs number of components; overview and magnified panel.

    Parameters
    ----------
    path : str or Path
    curves : list of dict
        Usually a train and a test curve (see the module docstring).
    title : str
    zoom_from : float, optional
        Start of the magnified right panel (thesis: 15 for Task1, 10 for Task2). Without it, or
        when fewer than two x values lie at or above it, one panel with error bars is drawn.
    """
    curves = _check_curves(curves)
    xs = np.unique(np.concatenate([c["x"] for c in curves])) if curves else np.array([])
    panels = [{"curves": curves, "title": "all components", "error_bars": zoom_from is None}]
    if zoom_from is not None and np.count_nonzero(xs >= zoom_from) >= 2:
        panels.append({"curves": curves, "title": f"from {zoom_from:g} components (error bars: "
                       "std over trials)", "error_bars": True, "x_min": zoom_from})
    else:
        panels[0]["error_bars"] = True
        panels[0]["title"] = "error bars: std over trials"
    return figure_curves(path, panels, title=title)


def figure_decision_surfaces(path, surfaces, extent, xlabel="y_11 [m]", ylabel="y_ee [m]",
                             title=None, pair_names=None):
    """Fig. 16: decision surfaces (the chosen expert pair over a task grid) as integer images.

    Parameters
    ----------
    path : str or Path
    surfaces : dict[str, array_like of int, shape (H, W)]
        Panel title -> label image; row 0 is the *top* (largest ``ylabel`` value), column 0 the
        smallest ``xlabel`` value.
    extent : tuple of 4 floats
        ``(x_min, x_max, y_min, y_max)`` of the grid.
    pair_names : dict[int, str], optional
        Label -> name in the colour key (e.g. ``"(2, 3)"``: expert 2 of the y_11 factor with
        expert 3 of the y_ee factor); default the label itself.

    Notes
    -----
    Colours index the pair: the same pair has the same colour in every panel (a fixed
    qualitative colour map over the union of labels), and a key below the panels maps each colour
    to its pair.
    """
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    if not isinstance(surfaces, dict) or not surfaces:
        raise ValueError("surfaces must be a non-empty dict title -> integer image")
    images = {}
    for name, img in surfaces.items():
        arr = np.asarray(img)
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"surface {name!r} must be a 2-D integer image, got {arr.dtype} {arr.shape}")
        images[name] = arr
    labels = np.unique(np.concatenate([a.ravel() for a in images.values()]))
    from matplotlib import colormaps

    base = colormaps["tab20"].colors
    colours = [base[i % len(base)] for i in range(len(labels))]
    cmap = ListedColormap(colours)
    norm = BoundaryNorm(np.arange(len(labels) + 1) - 0.5, len(labels))
    fig, axes = _subplots(len(images), (4.8 * len(images), 5.0))
    for ax, (name, arr) in zip(axes[0], images.items()):
        idx = np.searchsorted(labels, arr)
        ax.imshow(idx, cmap=cmap, norm=norm, extent=extent, origin="upper", aspect="auto",
                  interpolation="nearest")
        ax.set_title(f"{name} ({len(np.unique(arr))} pairs used)", fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
    names = pair_names or {}
    handles = [Patch(facecolor=c, edgecolor="0.3", label=names.get(int(v), str(int(v))))
               for v, c in zip(labels, colours)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 12), fontsize=7,
               title="pair (expert of factor 1, expert of factor 2)", title_fontsize=8,
               frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    rows = -(-len(handles) // 12)
    _layout(fig, rect=(0, 0.06 + 0.04 * rows, 1, 1))
    return _finish(fig, path)


def figure_loglik(path, histories, title, xlabel="EM iteration",
                  ylabel="log-likelihood per point"):
    """Fig. 18: log-likelihood per EM iteration, one line per run.

    Parameters
    ----------
    path : str or Path
    histories : dict[str, array_like, shape (n_iter,)]
        Label -> log-likelihood after every iteration (iteration 0 = the initialisation).
    """
    if not isinstance(histories, dict) or not histories:
        raise ValueError("histories must be a non-empty dict label -> 1-D array")
    fig, axes = _subplots(1, (5.6, 4.2))
    ax = axes[0][0]
    for label, h in histories.items():
        h = np.asarray(h, dtype=float)
        if h.ndim != 1 or h.size == 0:
            raise ValueError(f"history {label!r} must be a non-empty 1-D array, got shape {h.shape}")
        ax.plot(np.arange(h.size), h, marker="o", markersize=3, label=label)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    _layout(fig)
    return _finish(fig, path)


def figure_arm_motions(path, motions, title):
    """Arm configurations of a few test points: desired (demonstration) vs achieved (model).

    Parameters
    ----------
    path : str or Path
    motions : list of dict
        Each ``{"label": str, "desired": (T, n+1, 2), "achieved": (T, n+1, 2),
        "target": (m, 2) or None}``: joint positions over time (base first); the last time step
        drawn bold, earlier ones faint.
    """
    if not motions:
        raise ValueError("motions must be a non-empty list")
    # panel height from the drawn extent, so equal-aspect axes leave no empty band (tight layout)
    pts = np.concatenate([np.asarray(m[k], dtype=float).reshape(-1, 2) for m in motions
                          for k in ("desired", "achieved")])
    span = np.ptp(pts, axis=0) + 0.5
    height = float(np.clip(3.6 * span[1] / span[0] + 1.4, 2.4, 6.0))
    fig, axes = _subplots(len(motions), (4.2 * len(motions), height))
    for ax, m in zip(axes[0], motions):
        for key, colour in (("desired", "0.45"), ("achieved", "tab:blue")):
            pts = np.asarray(m[key], dtype=float)
            for t in range(0, pts.shape[0], max(1, pts.shape[0] // 6)):
                ax.plot(pts[t, :, 0], pts[t, :, 1], color=colour, alpha=0.15, linewidth=1)
            ax.plot(pts[-1, :, 0], pts[-1, :, 1], color=colour, linewidth=2, marker=".",
                    label=key)
        if m.get("target") is not None:
            tg = np.asarray(m["target"], dtype=float).reshape(-1, 2)
            ax.plot(tg[:, 0], tg[:, 1], "x", color="tab:red", markersize=9, label="target")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(m["label"], fontsize=9)
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=11)
    _layout(fig)
    return _finish(fig, path)
