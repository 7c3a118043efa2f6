"""Figures of a run (``omr sim``, ``omr plot``), drawn from the trace TABLE (column name → array).

The same code serves both commands: ``omr sim`` builds the table from the :class:`~hil.sim.SimResult` with
:func:`hil.sim.trace_table` (every ``sim.trace_every``-th step, exactly what ``trace.csv`` holds), ``omr plot``
reads ``trace.csv`` back. The bounds (k_c1, k_c2, k_b1, k_b2, torque limits) are written beside the trace as
``bounds.json`` by :func:`run_figures`, so ``omr plot`` redraws a run with the bounds it ran with.

matplotlib is imported lazily (only when a figure is drawn) and only through the object-oriented
:class:`matplotlib.figure.Figure` API with the Agg canvas — no pyplot, no global backend state, nothing left
open. The robot-side install has no matplotlib: drawing then raises :class:`MatplotlibMissingError` (a
:class:`tools.errors.UsageError`, exit 2).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_py.results import atomic_open, write_atomic
from tools.errors import UsageError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from firmware_py.config import Config
    from hil.sim import SimResult

#: a trace table: column name → 1-D array (one entry per logged step)
Table = Mapping[str, np.ndarray]

#: at most this many points per drawn line (min/max-preserving decimation)
MAX_POINTS = 5000
DPI = 100

AXES = ("x", "y", "theta")
AXIS_LABEL = ("x", "y", "θ")
POS_UNIT = ("m", "m", "rad")
VEL_UNIT = ("m/s", "m/s", "rad/s")
ACC_UNIT = ("m/s²", "m/s²", "rad/s²")
VEL_LABEL = ("vx", "vy", "ω")

Q_COLS = ("x", "y", "theta")
QD_COLS = ("x_d", "y_d", "theta_d")
V_COLS = ("vx", "vy", "omega")
VD_COLS = ("vx_d", "vy_d", "omega_d")
TAU_COLS = ("tau1", "tau2", "tau3")
DEM_COLS = ("v1", "v2", "v3")


def _ax_cols(prefix: str) -> tuple[str, str, str]:
    return (f"{prefix}_x", f"{prefix}_y", f"{prefix}_theta")


Z1_COLS, Z2_COLS = _ax_cols("z1"), _ax_cols("z2")
ALPHA_COLS, ZETA2_COLS = _ax_cols("alpha"), _ax_cols("zeta2")
FHAT_COLS, FTRUE_COLS = _ax_cols("Fhat"), _ax_cols("Ftrue")
LAM_COLS = _ax_cols("lam")
RHO_COL = "rho_hat"

#: the per-controller figures, in drawing order
FIGURES = ("q.png", "velocity.png", "errors.png", "nn.png", "adaptive.png", "torque.png", "xy.png")
#: the subset drawn for controllers without NN / ρ̂ / ζ2 / λ (PD)
PD_FIGURES = ("q.png", "velocity.png", "errors.png", "torque.png", "xy.png")
#: the comparison figures written into the output folder
COMPARISON_FIGURES = ("compare_q_error.png", "compare_velocity.png", "compare_torque.png", "compare_xy.png")

BOUNDS_FILE = "bounds.json"
TRACE_FILE = "trace.csv"
MATPLOTLIB_MISSING = "figures need matplotlib: pip install 'omni-dsc[plot]' or use --no-figures"

#: fixed colours so a controller looks the same in every comparison
CONTROLLER_COLOURS = {"blf-dsc": "C0", "quadratic-dsc": "C1", "pd": "C2"}
CONTROLLER_ORDER = ("blf-dsc", "quadratic-dsc", "pd")
#: controllers that have no NN, ρ̂, differentiator or anti-windup state
NON_ADAPTIVE = frozenset({"pd"})

#: zoom columns: the first seconds (transients, saturation) and the final window of the metrics (last 20 %)
TORQUE_ZOOM_S = 2.0
COMPARE_ZOOM_S = 5.0
FINAL_FRACTION = 0.2

_BOUND_STYLE = {"color": "tab:red", "ls": "--", "lw": 1.0}
_DESIRED_STYLE = {"color": "k", "ls": ":", "lw": 1.5}


class MatplotlibMissingError(UsageError):
    """matplotlib is not installed (robot-side install): exit 2 with an install hint."""


class TraceError(UsageError):
    """A run folder without a usable trace.csv / bounds.json (exit 2)."""


# --------------------------------------------------------------------------------------------- bounds
@dataclass(frozen=True)
class Bounds:
    """The bounds drawn as dashed lines (CONTROL.md eq. 7–8 and the barriers k_b)."""

    kc1: tuple[float, float, float]
    kc2: tuple[float, float, float]
    kb1: tuple[float, float, float]
    kb2: tuple[float, float, float]
    tau_min: tuple[float, float, float]  # magnitude of the lower limit: τ ≥ −tau_min
    tau_max: tuple[float, float, float]

    @classmethod
    def from_config(cls, cfg: Config) -> Bounds:
        c, d = cfg.constraints, cfg.dsc
        return cls(*(_vec3(v) for v in (c.kc1, c.kc2, d.kb1, d.kb2, c.tau_min, c.tau_max)))

    @classmethod
    def from_json(cls, path: Path) -> Bounds:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return cls(**{k: _vec3(data[k]) for k in cls.__dataclass_fields__})
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise TraceError(f"{path}: not a valid bounds file ({type(e).__name__}: {e})") from None

    def write(self, path: Path, **extra: Any) -> None:
        data = {**extra, **{k: list(v) for k, v in asdict(self).items()}}
        with atomic_open(path) as fh:
            fh.write(json.dumps(data, indent=2) + "\n")


def _vec3(v: Any) -> tuple[float, float, float]:
    a = [float(x) for x in v]
    if len(a) != 3 or not all(math.isfinite(x) and x > 0 for x in a):
        raise ValueError(f"expected 3 positive finite numbers, got {v!r}")
    return (a[0], a[1], a[2])


# ---------------------------------------------------------------------------------------------- tables
def table_from_columns(columns: Sequence[str], data: np.ndarray) -> dict[str, np.ndarray]:
    """A trace table from a header and a 2-D array (one column per name)."""
    data = np.asarray(data, float)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise TraceError(f"trace: {data.shape} data for {len(columns)} columns")
    return {name: data[:, i] for i, name in enumerate(columns)}


def table_from_result(res: SimResult, every: int) -> dict[str, np.ndarray]:
    """The table ``trace.csv`` holds for this run (every ``every``-th step), without going through a file."""
    from hil.sim import trace_table

    cols, data = trace_table(res, every)
    return table_from_columns(cols, data)


def read_table(path: Path) -> dict[str, np.ndarray]:
    """Read a ``trace.csv``; :class:`TraceError` if it is missing, empty or lacks the contract columns."""
    from firmware_py.metrics import TRACE_COLUMNS, read_trace

    if not path.is_file():
        raise TraceError(f"{path}: no such trace file")
    try:
        cols, data = read_trace(path)
    except (OSError, ValueError) as e:
        raise TraceError(f"{path}: cannot read the trace ({e})") from None
    missing = [c for c in TRACE_COLUMNS if c not in cols]
    if missing:
        raise TraceError(f"{path}: missing trace columns {', '.join(missing)}")
    if data.size == 0 or data.shape[0] < 1:
        raise TraceError(f"{path}: the trace has no data rows")
    return table_from_columns(cols, data)


def _has(tb: Table, cols: Sequence[str]) -> bool:
    return all(c in tb for c in cols)


def _stack(tb: Table, cols: Sequence[str]) -> np.ndarray:
    return np.column_stack([tb[c] for c in cols])


def is_adaptive(controller: str, tb: Table) -> bool:
    """Whether the NN / ρ̂ / ζ2 / λ panels make sense: not PD, columns present and not all identically zero."""
    cols = (*FHAT_COLS, *ZETA2_COLS, *LAM_COLS, RHO_COL)
    if controller in NON_ADAPTIVE or not _has(tb, cols):
        return False
    return any(np.any(tb[c] != 0.0) for c in cols)


def expected_figures(controller: str, tb: Table) -> tuple[str, ...]:
    """The per-controller PNGs :func:`trace_figures` writes for this table."""
    names = FIGURES if is_adaptive(controller, tb) else PD_FIGURES
    if not _has(tb, (*Z1_COLS, *Z2_COLS)):
        names = tuple(n for n in names if n != "errors.png")
    return names


# -------------------------------------------------------------------------------------------- decimation
def decimate_indices(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of at most ``max_points`` samples of ``y`` that keep every chunk's min and max (and the ends).

    Spikes (saturation transients, PD's torque peaks) survive, unlike with plain striding.
    """
    y = np.asarray(y, float)
    n = len(y)
    if n <= max_points:
        return np.arange(n)
    nb = max(1, (max_points - 2) // 2)
    chunk = -(-n // nb)
    pad = nb * chunk - n
    yy = np.concatenate([y, np.full(pad, y[-1])]) if pad else y
    yy = np.where(np.isfinite(yy), yy, 0.0).reshape(nb, chunk)
    base = np.arange(nb) * chunk
    idx = np.concatenate(([0, n - 1], base + yy.argmin(axis=1), base + yy.argmax(axis=1)))
    idx = np.unique(idx)
    return idx[idx < n]


def _stride(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(int))


# ----------------------------------------------------------------------------------------- matplotlib
def _figure_class() -> type[Figure]:
    try:
        import matplotlib

        matplotlib.rcParams  # noqa: B018 (touch: a broken install fails here, not mid-drawing)
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise MatplotlibMissingError(MATPLOTLIB_MISSING) from None
    del FigureCanvasAgg  # imported to make sure the Agg canvas (PNG) is there
    return Figure


def _new_figure(nrows: int, ncols: int, title: str, size: tuple[float, float]) -> tuple[Figure, np.ndarray]:
    Figure = _figure_class()
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    axs = fig.subplots(nrows, ncols, sharex="col", squeeze=False)
    fig.suptitle(title, fontsize=13)
    for ax in axs.flat:
        ax.grid(True, alpha=0.3)
    return fig, axs


def _save(fig: Figure, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=DPI, format=path.suffix.lstrip(".") or "png"))
    fig.clear()  # no pyplot registry to close from; drop the artists now
    return path


def _line(ax: Axes, t: np.ndarray, y: np.ndarray, sel: np.ndarray | None = None, **kw: Any) -> None:
    if sel is not None:
        t, y = t[sel], y[sel]
    i = decimate_indices(y)
    ax.plot(t[i], y[i], **kw)


def _first(t: np.ndarray, seconds: float) -> np.ndarray | None:
    """Indices of the first ``seconds`` of the run, or None when the run is too short for a zoom to help."""
    if len(t) < 4 or t[-1] - t[0] < 2.0 * seconds:
        return None
    return np.flatnonzero(t <= t[0] + seconds)


def _final(t: np.ndarray, fraction: float = FINAL_FRACTION) -> np.ndarray | None:
    """Indices of the final window (last ``fraction`` of the steps, as ``final_rms_error``), or None."""
    n = len(t)
    if n < 20:
        return None
    return np.arange(int((1.0 - fraction) * n), n)


def _symlog(ax: Axes, linthresh: float) -> None:
    from matplotlib.ticker import FuncFormatter

    ax.set_yscale("symlog", linthresh=linthresh, linscale=1.0)
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))


def _bounds(ax: Axes, hi: float, lo: float | None = None, label: str | None = None) -> None:
    ax.axhline(hi, label=label, **_BOUND_STYLE)
    ax.axhline(-(hi if lo is None else lo), **_BOUND_STYLE)


def _legend(ax: Axes, **kw: Any) -> None:
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85, **kw)


def _finish_time_axes(axs: np.ndarray) -> None:
    for ax in axs[-1, :]:
        ax.set_xlabel("t [s]")


# ------------------------------------------------------------------------------------ per-run figures
def _fig_q(tb: Table, b: Bounds, name: str) -> Figure:
    fig, axs = _new_figure(3, 1, f"{name}: pose q = x1 vs desired x1d", (9, 7.5))
    t = tb["t"]
    for i, ax in enumerate(axs[:, 0]):
        _line(ax, t, tb[Q_COLS[i]], color="C0", lw=1.4, label="actual")
        _line(ax, t, tb[QD_COLS[i]], label="desired", **_DESIRED_STYLE)
        _bounds(ax, b.kc1[i], label="±kc1")
        ax.set_ylabel(f"{AXIS_LABEL[i]} [{POS_UNIT[i]}]")
        _legend(ax, ncol=3)
    _finish_time_axes(axs)
    return fig


def _fig_velocity(tb: Table, b: Bounds, name: str) -> Figure:
    fig, axs = _new_figure(3, 1, f"{name}: velocity x2 with the bounds ±kc2", (9, 7.5))
    t = tb["t"]
    for i, ax in enumerate(axs[:, 0]):
        _line(ax, t, tb[V_COLS[i]], color="C0", lw=1.4, label="actual")
        if VD_COLS[i] in tb:
            _line(ax, t, tb[VD_COLS[i]], label="desired ẋ1d", **_DESIRED_STYLE)
        _bounds(ax, b.kc2[i], label="±kc2")
        ax.set_ylabel(f"{VEL_LABEL[i]} [{VEL_UNIT[i]}]")
        _legend(ax, ncol=3)
    _finish_time_axes(axs)
    return fig


def _fig_errors(tb: Table, b: Bounds, name: str, adaptive: bool) -> Figure:
    fig, axs = _new_figure(3, 2, f"{name}: tracking errors with the barriers ±kb", (12, 7.5))
    t = tb["t"]
    z2_name = "z2 = x2 − α" if adaptive else "z2 = x2 − ẋ1d"
    axs[0, 0].set_title("z1 = x1 − x1d", fontsize=11)
    axs[0, 1].set_title(z2_name, fontsize=11)
    for i in range(3):
        a1, a2 = axs[i, 0], axs[i, 1]
        _line(a1, t, tb[Z1_COLS[i]], color="C0", lw=1.4, label=f"z1 {AXIS_LABEL[i]}")
        _bounds(a1, b.kb1[i], label="±kb1")
        a1.set_ylabel(f"z1 {AXIS_LABEL[i]} [{POS_UNIT[i]}]")
        _line(a2, t, tb[Z2_COLS[i]], color="C1", lw=1.4, label=f"z2 {AXIS_LABEL[i]}")
        _bounds(a2, b.kb2[i], label="±kb2")
        a2.set_ylabel(f"z2 {AXIS_LABEL[i]} [{VEL_UNIT[i]}]")
        _legend(a1, ncol=2)
        _legend(a2, ncol=2)
    _finish_time_axes(axs)
    return fig


def _fig_nn(tb: Table, b: Bounds, name: str) -> Figure:
    del b
    truth = _has(tb, FTRUE_COLS)  # a robot's trace has no true F (only a simulator knows it)
    fig, axs = _new_figure(3, 1, f"{name}: NN estimate F̂" + (" vs true F + d" if truth else ""), (9, 7.5))
    t = tb["t"]
    for i, ax in enumerate(axs[:, 0]):
        if truth:
            _line(ax, t, tb[FTRUE_COLS[i]], color="k", lw=1.2, ls="--", label="true F + d")
        _line(ax, t, tb[FHAT_COLS[i]], color="C0", lw=1.4, label="NN estimate F̂")
        ax.set_ylabel(f"{AXIS_LABEL[i]} [{ACC_UNIT[i]}]")
        _legend(ax, ncol=2)
    _finish_time_axes(axs)
    return fig


def alpha_dot(tb: Table) -> np.ndarray:
    """α̇ by numerical differentiation (central differences) of the α columns over t; (n, 3)."""
    a = _stack(tb, ALPHA_COLS)
    t = tb["t"]
    if len(t) < 2:
        return np.zeros_like(a)
    return np.gradient(a, t, axis=0)


def _fig_adaptive(tb: Table, b: Bounds, name: str) -> Figure:
    del b
    fig, axs = _new_figure(4, 1, f"{name}: robust gain ρ̂ and differentiator output ζ2 vs α̇", (9, 9))
    t = tb["t"]
    ax = axs[0, 0]
    _line(ax, t, tb[RHO_COL], color="C4", lw=1.4, label="ρ̂")
    ax.set_ylabel("ρ̂ [m/s², rad/s²]")
    _legend(ax)
    ad = alpha_dot(tb)
    for i in range(3):
        ax = axs[i + 1, 0]
        _line(ax, t, ad[:, i], color="k", lw=1.2, ls="--", label="α̇ (numerical)")
        _line(ax, t, tb[ZETA2_COLS[i]], color="C0", lw=1.4, label="ζ2")
        ax.set_ylabel(f"{AXIS_LABEL[i]} [{ACC_UNIT[i]}]")
        _legend(ax, ncol=2)
    _finish_time_axes(axs)
    return fig


def _fig_torque(tb: Table, b: Bounds, name: str, adaptive: bool) -> Figure:
    t = tb["t"]
    zoom = _first(t, TORQUE_ZOOM_S)
    cols: list[np.ndarray | None] = [None] if zoom is None else [None, zoom]
    ncols = len(cols) + (1 if adaptive else 0)
    title = f"{name}: wheel torque τ (applied) and v (demanded)" + (", anti-windup state λ" if adaptive else "")
    fig, axs = _new_figure(3, ncols, title, (4.6 * ncols + 1.5, 7.5))
    for j, sel in enumerate(cols):
        if sel is not None:
            axs[0, j].set_title(f"first {TORQUE_ZOOM_S:g} s", fontsize=11)
        elif zoom is not None:
            axs[0, j].set_title("whole run", fontsize=11)
        for i in range(3):
            ax = axs[i, j]
            if np.array_equal(tb[DEM_COLS[i]], tb[TAU_COLS[i]]):  # unsaturated controller (or never saturated)
                _line(ax, t, tb[TAU_COLS[i]], sel, color="C0", lw=1.4, label="applied τ = demanded v")
            else:
                _line(ax, t, tb[DEM_COLS[i]], sel, color="C1", lw=1.0, alpha=0.9, label="demanded v")
                _line(ax, t, tb[TAU_COLS[i]], sel, color="C0", lw=1.4, label="applied τ")
            _bounds(ax, b.tau_max[i], b.tau_min[i], label="limits")
            ax.set_ylabel(f"wheel {i + 1} [N·m]")
            _legend(ax, ncol=3)
    if adaptive:
        j = ncols - 1
        axs[0, j].set_title("anti-windup state λ (eq. 23)", fontsize=11)
        for i in range(3):
            ax = axs[i, j]
            _line(ax, t, tb[LAM_COLS[i]], color="C3", lw=1.4, label=f"λ {AXIS_LABEL[i]}")
            ax.set_ylabel(f"λ {AXIS_LABEL[i]} [{VEL_UNIT[i]}]")
            _legend(ax)
    _finish_time_axes(axs)
    return fig


def _finish_xy(ax: Axes, b: Bounds) -> None:
    """The common end of the XY-path axes: the ±kc1 box, labels, equal aspect, legend."""
    _kc1_box(ax, b)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    _legend(ax)


def _kc1_box(ax: Axes, b: Bounds) -> None:
    kx, ky = b.kc1[0], b.kc1[1]
    ax.plot([-kx, kx, kx, -kx, -kx], [-ky, -ky, ky, ky, -ky], label="±kc1", **_BOUND_STYLE)


def _fig_xy(tb: Table, b: Bounds, name: str) -> Figure:
    fig, axs = _new_figure(1, 1, f"{name}: XY path", (7.5, 8))
    ax = axs[0, 0]
    i = _stride(len(tb["t"]))
    ax.plot(tb["x_d"][i], tb["y_d"][i], label="desired", **_DESIRED_STYLE)
    ax.plot(tb["x"][i], tb["y"][i], color="C0", lw=1.4, label="actual")
    ax.plot(tb["x"][0], tb["y"][0], "o", color="C0", ms=8, label="start (actual)")
    ax.plot(tb["x_d"][0], tb["y_d"][0], "s", color="k", mfc="none", ms=8, label="start (desired)")
    _finish_xy(ax, b)
    return fig


def trace_figures(tb: Table, bounds: Bounds, controller: str, folder: Path) -> list[Path]:
    """Draw the per-controller figures of one trace table into ``folder``; returns the PNGs written."""
    folder.mkdir(parents=True, exist_ok=True)
    adaptive = is_adaptive(controller, tb)
    draw = {
        "q.png": lambda: _fig_q(tb, bounds, controller),
        "velocity.png": lambda: _fig_velocity(tb, bounds, controller),
        "errors.png": lambda: _fig_errors(tb, bounds, controller, adaptive),
        "nn.png": lambda: _fig_nn(tb, bounds, controller),
        "adaptive.png": lambda: _fig_adaptive(tb, bounds, controller),
        "torque.png": lambda: _fig_torque(tb, bounds, controller, adaptive),
        "xy.png": lambda: _fig_xy(tb, bounds, controller),
    }
    return [_save(draw[n](), folder / n) for n in expected_figures(controller, tb)]


# ---------------------------------------------------------------------------------- comparison figures
def _colour(name: str, k: int) -> str:
    return CONTROLLER_COLOURS.get(name, f"C{3 + k}")


def _fig_compare_q_error(tables: Mapping[str, Table]) -> Figure:
    first = next(iter(tables.values()))
    final = _final(first["t"])
    ncols = 1 if final is None else 2
    fig, axs = _new_figure(3, ncols, "tracking error x1 − x1d, all controllers", (7.5 * ncols + 1.5, 7.5))
    if final is not None:
        axs[0, 0].set_title("whole run", fontsize=11)
        axs[0, 1].set_title(f"final window (last {FINAL_FRACTION:.0%}: final_rms_error)", fontsize=11)
    for j in range(ncols):
        for i in range(3):
            ax = axs[i, j]
            for k, (name, tb) in enumerate(tables.items()):
                sel = _final(tb["t"]) if j == 1 else None
                err = tb[Q_COLS[i]] - tb[QD_COLS[i]]
                _line(ax, tb["t"], err, sel, color=_colour(name, k), lw=1.3, label=name)
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_ylabel(f"{AXIS_LABEL[i]} − {AXIS_LABEL[i]}d [{POS_UNIT[i]}]")
            _legend(ax, ncol=len(tables))
    _finish_time_axes(axs)
    return fig


def _compare_columns(tables: Mapping[str, Table]) -> list[bool]:
    """[whole run] or [whole run, first COMPARE_ZOOM_S s] when every run is long enough for the zoom."""
    zoom = all(_first(tb["t"], COMPARE_ZOOM_S) is not None for tb in tables.values())
    return [False, True] if zoom else [False]


def _fig_compare_velocity(tables: Mapping[str, Table], b: Bounds) -> Figure:
    cols = _compare_columns(tables)
    n = len(cols)
    fig, axs = _new_figure(3, n, "velocity x2 with the bounds ±kc2, all controllers", (7.5 * n + 1.5, 7.5))
    for j, zoomed in enumerate(cols):
        if n > 1:
            axs[0, j].set_title(f"first {COMPARE_ZOOM_S:g} s" if zoomed else "whole run", fontsize=11)
        for i in range(3):
            ax = axs[i, j]
            for k, (name, tb) in enumerate(tables.items()):
                sel = _first(tb["t"], COMPARE_ZOOM_S) if zoomed else None
                _line(ax, tb["t"], tb[V_COLS[i]], sel, color=_colour(name, k), lw=1.3, label=name)
            _bounds(ax, b.kc2[i], label="±kc2")
            ax.set_ylabel(f"{VEL_LABEL[i]} [{VEL_UNIT[i]}]")
            _legend(ax, ncol=len(tables) + 1)
    _finish_time_axes(axs)
    return fig


def _fig_compare_torque(tables: Mapping[str, Table], b: Bounds) -> Figure:
    lim = max(*b.tau_max, *b.tau_min)
    cols = _compare_columns(tables)
    n = len(cols)
    title = f"demanded wheel torque v, all controllers (symlog axis: linear inside ±{lim:g} N·m, log outside)"
    fig, axs = _new_figure(3, n, title, (7.5 * n + 1.5, 7.5))
    for j, zoomed in enumerate(cols):
        if n > 1:
            axs[0, j].set_title(f"first {COMPARE_ZOOM_S:g} s" if zoomed else "whole run", fontsize=11)
        for i in range(3):
            ax = axs[i, j]
            for k, (name, tb) in enumerate(tables.items()):
                sel = _first(tb["t"], COMPARE_ZOOM_S) if zoomed else None
                _line(ax, tb["t"], tb[DEM_COLS[i]], sel, color=_colour(name, k), lw=1.2, label=name)
            _bounds(ax, b.tau_max[i], b.tau_min[i], label="torque limits")
            _symlog(ax, lim)
            ax.set_ylabel(f"v{i + 1} [N·m]")
            _legend(ax, ncol=len(tables) + 1)
    _finish_time_axes(axs)
    return fig


def _fig_compare_xy(tables: Mapping[str, Table], b: Bounds) -> Figure:
    fig, axs = _new_figure(1, 1, "XY path, all controllers", (7.5, 8))
    ax = axs[0, 0]
    first = next(iter(tables.values()))
    i = _stride(len(first["t"]))
    ax.plot(first["x_d"][i], first["y_d"][i], label="desired", **_DESIRED_STYLE)
    for k, (name, tb) in enumerate(tables.items()):
        j = _stride(len(tb["t"]))
        ax.plot(tb["x"][j], tb["y"][j], color=_colour(name, k), lw=1.3, label=name)
    ax.plot(first["x"][0], first["y"][0], "o", color="k", ms=8, label="start (actual)")
    ax.plot(first["x_d"][0], first["y_d"][0], "s", color="k", mfc="none", ms=8, label="start (desired)")
    _finish_xy(ax, b)
    return fig


def compare_tables(tables: Mapping[str, Table], bounds: Bounds, out_dir: Path) -> list[Path]:
    """Draw the comparison figures of several runs (controller name → table) into ``out_dir``."""
    if not tables:
        raise TraceError("comparison figures: no runs")
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = (
        _fig_compare_q_error(tables),
        _fig_compare_velocity(tables, bounds),
        _fig_compare_torque(tables, bounds),
        _fig_compare_xy(tables, bounds),
    )
    return [_save(f, out_dir / n) for f, n in zip(figs, COMPARISON_FIGURES, strict=True)]


# ------------------------------------------------------------------------------------- entry points
def run_figures(cfg: Config, res: SimResult, folder: Path) -> list[Path]:
    """``omr sim``: write ``bounds.json`` and the per-controller PNGs of one run into ``folder``."""
    _figure_class()  # fail early (MatplotlibMissingError) before writing anything
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bounds = Bounds.from_config(cfg)
    bounds.write(folder / BOUNDS_FILE, controller=res.controller, Ts=cfg.sim.Ts, trace_every=cfg.sim.trace_every)
    return trace_figures(table_from_result(res, cfg.sim.trace_every), bounds, res.controller, folder)


def comparison_figures(cfg: Config, results: Sequence[SimResult], out_dir: Path) -> list[Path]:
    """``omr sim --controller all``: the comparison PNGs of all runs on the same axes, into ``out_dir``."""
    _figure_class()
    tables = {r.controller: table_from_result(r, cfg.sim.trace_every) for r in results}
    return compare_tables(tables, Bounds.from_config(cfg), Path(out_dir))


def _run_name(folder: Path) -> str:
    for f in (folder / BOUNDS_FILE, folder / "metrics.json"):
        if f.is_file():
            try:
                name = json.loads(f.read_text(encoding="utf-8")).get("controller")
            except (OSError, ValueError, AttributeError):
                continue
            if isinstance(name, str) and name:
                return name
    return folder.name


def find_runs(path: Path) -> list[Path]:
    """The run folders under ``path``: ``path`` itself if it holds a trace.csv, else its subfolders that do
    (known controllers first, in the paper's order)."""
    path = Path(path)
    if not path.is_dir():
        raise TraceError(f"{path}: no such folder")
    if (path / TRACE_FILE).is_file():
        return [path]
    runs = [d for d in path.iterdir() if d.is_dir() and (d / TRACE_FILE).is_file()]
    rank = {n: k for k, n in enumerate(CONTROLLER_ORDER)}
    runs.sort(key=lambda d: (rank.get(d.name, len(rank)), d.name))
    if not runs:
        raise TraceError(
            f"{path}: no {TRACE_FILE} here or in its subfolders (expected {path}/<controller>/{TRACE_FILE},"
            " as written by `omr sim --out DIR`)"
        )
    return runs


def plot_dir(path: Path, cfg: Config | None = None) -> dict[Path, list[Path]]:
    """``omr plot DIR``: redraw every run's figures from its trace.csv, and the comparisons if several.

    Bounds: from ``cfg`` when given (``--config``), else each run's ``bounds.json``, else the embedded paper
    scenario. Returns folder → PNGs written.
    """
    _figure_class()
    path = Path(path)
    runs = find_runs(path)
    default: Bounds | None = Bounds.from_config(cfg) if cfg is not None else None
    written: dict[Path, list[Path]] = {}
    tables: dict[str, Table] = {}
    first_bounds: Bounds | None = None
    for run in runs:
        tb = read_table(run / TRACE_FILE)
        if default is None and (run / BOUNDS_FILE).is_file():
            bounds = Bounds.from_json(run / BOUNDS_FILE)
        else:
            if default is None:
                from firmware_py.config import load_config

                default = Bounds.from_config(load_config(None))
            bounds = default
        first_bounds = first_bounds or bounds
        name = _run_name(run)
        written[run] = trace_figures(tb, bounds, name, run)
        tables[name if name not in tables else f"{name} ({run.name})"] = tb
    if len(tables) > 1 and first_bounds is not None:
        written[path] = compare_tables(tables, first_bounds, path)
    return written
