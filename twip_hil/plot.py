"""The paper's figure panels for a run: (a) theta and theta_dot, (b) phi_dot and tau vs time.

matplotlib is an optional extra (``twip-hil[plot]``), imported only when a plot is drawn. The
figure is rendered with the Agg canvas directly, so no GUI backend or pyplot state is involved.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from twip_hil.errors import UsageError

INSTALL_HINT = "pip install 'twip-hil[plot]'"


class PlotUnavailable(UsageError):
    """matplotlib is not installed."""


def check_target(path: Path | str) -> None:
    """Fail before a run, not after it: PlotUnavailable (saying how to install matplotlib)
    without matplotlib, ValueError for a file type it cannot write or a directory that is
    missing or not writable."""
    import os

    directory = Path(path).parent
    if not directory.is_dir():
        raise UsageError(f"cannot plot to {str(path)!r}: no directory {str(directory)!r}")
    if not os.access(directory, os.W_OK):
        raise UsageError(f"cannot plot to {str(path)!r}: {str(directory)!r} is not writable")
    _, canvas = _agg()
    suffix = Path(path).suffix.lstrip(".").lower()
    supported = canvas.get_supported_filetypes()
    if suffix not in supported:
        raise UsageError(
            f"cannot plot to {str(path)!r}: the file name must end in one of "
            f"{', '.join('.' + s for s in sorted(supported))}"
        )


def _agg() -> tuple[Any, Any]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise PlotUnavailable(f"plotting needs matplotlib: {INSTALL_HINT}") from None
    return Figure, FigureCanvasAgg


ASKED_LABEL = "asked (unsaturated)"
DEFAULT_DPI = 110
DEFAULT_SIZE_IN = (11.0, 6.5)
CONTROLLER_NAMES = {"hinf": "nonlinear $H_\\infty$", "lqr": "LQR"}


@dataclass(frozen=True)
class Mark:
    """An event drawn above the panels: a push (``direction`` its sign, drawn as an arrow, as
    the paper's Fig. 4 does) or a fault (``direction`` 0)."""

    t_s: float
    label: str
    direction: int = 0


def push_mark(t_s: float, torque_Nm: float) -> Mark:
    """A push as sim and replay both label it."""
    return Mark(t_s, f"{torque_Nm:+g}", 1 if torque_Nm > 0 else -1)


def panel_title(
    scenario: str | None, controller: str, theta0_deg: float | None, rate_hz: float | None
) -> str:
    """``fig4 · nonlinear H∞ · θ0 = 60° · 100 Hz``: the same words for sim and replay."""
    parts = [scenario or "run", CONTROLLER_NAMES.get(controller, controller)]
    if theta0_deg is not None:
        parts.append(f"$\\theta_0$ = {theta0_deg:g}°")
    if rate_hz is not None:
        parts.append(f"{rate_hz:g} Hz")
    return " · ".join(parts)


def parse_size(text: str) -> tuple[float, float]:
    """``11x6.5`` (inches) -> (11.0, 6.5); ValueError otherwise."""
    width, sep, height = text.lower().partition("x")
    try:
        size = (float(width), float(height))
    except ValueError:
        raise UsageError(f"bad --size {text!r}: WIDTHxHEIGHT in inches, e.g. 11x6.5") from None
    if not sep or not all(math.isfinite(v) and 1 <= v <= 100 for v in size):
        raise UsageError(f"bad --size {text!r}: WIDTHxHEIGHT in inches, each 1 to 100")
    return size


def check_dpi(dpi: int) -> int:
    if not 20 <= dpi <= 1200:
        raise UsageError(f"bad --dpi {dpi}: 20 to 1200")
    return dpi


def plot_panels(
    path: Path | str,
    *series: Sequence[float],
    dpi: int = DEFAULT_DPI,
    **options: Any,
) -> Path:
    """Draw ``panel_figure(*series, **options)`` to ``path`` (format from its suffix)."""
    check_target(path)
    figure = panel_figure(*series, **options)
    out = Path(path)
    figure.savefig(out, dpi=dpi)
    return out


def panel_figure(
    t_s: Sequence[float],
    theta_rad: Sequence[float],
    theta_dot_rad_s: Sequence[float],
    phi_dot_rad_s: Sequence[float],
    tau_Nm: Sequence[float],
    *,
    marks: Sequence[Mark] = (),
    extra_tau: tuple[str, Sequence[float]] | None = None,
    title: str | None = None,
    tau_limit_Nm: float | None = None,
    size_in: tuple[float, float] = DEFAULT_SIZE_IN,
) -> Any:
    """The paper's Fig. 3/4 panels, a matplotlib Figure on the Agg canvas.

    Left, (a): theta and theta_dot, both in degrees; right, (b): phi_dot and the torque tau
    applied. The tau axis is scaled to what was applied and to the +-``tau_limit_Nm`` drawn
    on it; ``extra_tau`` (label, series), e.g. the unsaturated request, is drawn faint over it
    and clipped there. ``marks`` go in a strip above the panels, off the curves.
    """
    n = len(t_s)
    series = {
        "theta_rad": theta_rad,
        "theta_dot_rad_s": theta_dot_rad_s,
        "phi_dot_rad_s": phi_dot_rad_s,
        "tau_Nm": tau_Nm,
    }
    if extra_tau is not None:
        series[f"extra_tau ({extra_tau[0]})"] = extra_tau[1]
    if n == 0:
        raise UsageError("nothing to plot: the time series is empty")
    for name, values in series.items():
        if len(values) != n:
            raise UsageError(f"{name} has {len(values)} samples, t_s has {n}")

    Figure, FigureCanvasAgg = _agg()
    fig = Figure(figsize=size_in, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    (ax_theta, ax_phi_dot), (ax_theta_dot, ax_tau) = axes
    ax_theta.plot(t_s, [math.degrees(v) for v in theta_rad], color="C0", linewidth=1.2)
    ax_theta.set_ylabel(r"$\theta$ [deg]")
    ax_theta_dot.plot(t_s, [math.degrees(v) for v in theta_dot_rad_s], color="C0", linewidth=1)
    ax_theta_dot.set_ylabel(r"$\dot{\theta}$ [deg/s]")
    ax_phi_dot.plot(t_s, phi_dot_rad_s, color="C1", linewidth=1.2)
    ax_phi_dot.set_ylabel(r"$\dot{\varphi}$ [rad/s]")
    _draw_tau(ax_tau, t_s, tau_Nm, extra_tau, tau_limit_Nm)
    pushes = " (arrows: pushes, N m)" if any(m.direction for m in marks) else ""
    pad = 30 if marks else 6  # above the strip of marks
    ax_theta.set_title(
        r"(a) pendulum: $\theta$, $\dot{\theta}$" + pushes, loc="left", fontsize="medium", pad=pad
    )
    ax_phi_dot.set_title(
        r"(b) wheels: $\dot{\varphi}$, $\tau$", loc="left", fontsize="medium", pad=pad
    )
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="0.6", linewidth=0.6)
        for mark in marks:
            if mark.direction == 0:
                ax.axvline(mark.t_s, color="C3", linestyle=":", linewidth=0.9, alpha=0.7)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    _draw_marks(ax_theta, marks)
    _draw_marks(ax_phi_dot, marks)
    if title:
        fig.suptitle(title)
    return fig


def _finite_abs_max(values: Sequence[float]) -> float:
    return max((abs(v) for v in values if math.isfinite(v)), default=0.0)


def _draw_tau(
    ax: Any,
    t_s: Sequence[float],
    tau_Nm: Sequence[float],
    extra_tau: tuple[str, Sequence[float]] | None,
    limit_Nm: float | None,
) -> None:
    """tau applied; the faint extra line clipped to the applied range and the limit."""
    ax.plot(t_s, tau_Nm, color="C1", linewidth=1.2, label=r"$\tau$ applied")
    if extra_tau is not None:
        label, values = extra_tau
        ax.plot(t_s, values, color="C3", linewidth=0.8, alpha=0.4, label=label)
    top = max(_finite_abs_max(tau_Nm), limit_Nm or 0.0) or 1.0
    if limit_Nm is not None:
        for sign in (1, -1):
            ax.axhline(sign * limit_Nm, color="0.3", linestyle="--", linewidth=0.8)
        ax.annotate(
            f"$\\pm${limit_Nm:g} N m limit",
            (1.0, limit_Nm),
            xycoords=("axes fraction", "data"),
            xytext=(-2, 2),
            textcoords="offset points",
            ha="right",
            va="bottom",
            fontsize="x-small",
            color="0.3",
        )
    ax.set_ylim(-1.15 * top, 1.15 * top)
    ax.set_ylabel(r"$\tau$ [N m]")
    if extra_tau is not None:
        ax.legend(loc="lower right", fontsize="x-small")


def _draw_marks(ax: Any, marks: Sequence[Mark]) -> None:
    """Arrows (pushes) and labels above the axes, outside the plotted area."""
    for mark in marks:
        if mark.direction:
            low, high = 1.01, 1.09  # the strip above the axes, in axes fractions
            head, tail = (high, low) if mark.direction > 0 else (low, high)
            ax.annotate(
                "",
                (mark.t_s, head),
                xytext=(mark.t_s, tail),
                xycoords=("data", "axes fraction"),
                arrowprops={"arrowstyle": "-|>", "color": "C2", "linewidth": 1.2},
                annotation_clip=False,
            )
        ax.annotate(
            mark.label,
            (mark.t_s, 1.1),
            xycoords=("data", "axes fraction"),
            ha="center",
            va="bottom",
            fontsize="x-small",
            color="C2" if mark.direction else "C3",
            annotation_clip=False,
        )


@dataclass(frozen=True)
class WorkspacePanel:
    """One controller's samples for the workspace map; ``settling_time_s`` None where it never
    settled; ``boundary``: (x, y) points of the searched boundary, drawn as a line."""

    title: str
    x: Sequence[float]
    y: Sequence[float]
    settling_time_s: Sequence[float | None]
    recovered: Sequence[bool]
    boundary: Sequence[tuple[float, float]] = ()


def plot_workspace(
    path: Path | str, panels: Sequence[WorkspacePanel], *, x_label: str, y_label: str
) -> Path:
    """The workspace map: a panel per controller, side by side on shared axes; recovered
    samples coloured by settling time, failures as grey crosses, the boundary as a line."""
    if not panels or not any(len(p.x) for p in panels):
        raise UsageError("nothing to plot: no samples")
    check_target(path)
    Figure, FigureCanvasAgg = _agg()
    fig = Figure(figsize=(4.2 * len(panels) + 1.2, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(panels), sharex=True, sharey=True, squeeze=False)[0]
    settled = [
        t
        for p in panels
        for t, ok in zip(p.settling_time_s, p.recovered, strict=True)
        if ok and t is not None
    ]
    top = max(settled, default=1.0) or 1.0
    scatter = None
    for ax, panel in zip(axes, panels, strict=True):
        ok = [i for i, r in enumerate(panel.recovered) if r]
        bad = [i for i, r in enumerate(panel.recovered) if not r]
        ax.scatter(
            [panel.x[i] for i in bad],
            [panel.y[i] for i in bad],
            marker="x",
            s=14,
            color="0.55",
            linewidths=0.8,
            label="not recovered",
        )
        scatter = ax.scatter(
            [panel.x[i] for i in ok],
            [panel.y[i] for i in ok],
            c=[panel.settling_time_s[i] for i in ok],
            cmap="viridis",
            vmin=0.0,
            vmax=top,
            s=16,
            label="recovered",
        )
        if panel.boundary:
            bx, by = zip(*panel.boundary, strict=True)
            ax.plot(bx, by, color="C3", marker="o", linewidth=1.2, label="boundary")
        ax.set_title(panel.title)
        ax.set_xlabel(x_label)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(y_label)
    axes[-1].legend(loc="lower right", fontsize="small")
    if scatter is not None:
        fig.colorbar(scatter, ax=list(axes), label="settling time [s]")
    out = Path(path)
    fig.savefig(out, dpi=90)
    return out
