"""The paper's figure panels for a run: (a) theta and theta_dot, (b) phi_dot and tau vs time.

matplotlib is an optional extra (``twip-hil[plot]``), imported only when a plot is drawn. The
figure is rendered with the Agg canvas directly, so no GUI backend or pyplot state is involved.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

INSTALL_HINT = "pip install 'twip-hil[plot]'"


class PlotUnavailable(RuntimeError):
    """matplotlib is not installed."""


def check_target(path: Path | str) -> None:
    """Fail before a run, not after it: PlotUnavailable (saying how to install matplotlib)
    without matplotlib, ValueError for a file type it cannot write."""
    _, canvas = _agg()
    suffix = Path(path).suffix.lstrip(".").lower()
    supported = canvas.get_supported_filetypes()
    if suffix not in supported:
        raise ValueError(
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


def plot_panels(
    path: Path | str,
    t_s: Sequence[float],
    theta_rad: Sequence[float],
    theta_dot_rad_s: Sequence[float],
    phi_dot_rad_s: Sequence[float],
    tau_Nm: Sequence[float],
    *,
    marks: Sequence[tuple[float, str]] = (),
    extra_tau: tuple[str, Sequence[float]] | None = None,
) -> Path:
    """Draw the panels to ``path`` (format from its suffix, e.g. .png); returns the path.

    ``marks``: (t_s, label) pairs drawn as vertical lines (pushes, faults). ``extra_tau``:
    (label, series) drawn over tau, e.g. the unsaturated torque the controller asked for.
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
        raise ValueError("nothing to plot: the time series is empty")
    for name, values in series.items():
        if len(values) != n:
            raise ValueError(f"{name} has {len(values)} samples, t_s has {n}")

    check_target(path)
    Figure, FigureCanvasAgg = _agg()
    fig = Figure(figsize=(11, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True)
    (ax_theta, ax_phi_dot), (ax_theta_dot, ax_tau) = axes
    ax_theta.plot(t_s, [math.degrees(v) for v in theta_rad], color="C0")
    ax_theta.set_ylabel("theta [deg]")
    ax_theta.set_title("(a) pendulum")
    ax_theta_dot.plot(t_s, theta_dot_rad_s, color="C0")
    ax_theta_dot.set_ylabel("theta_dot [rad/s]")
    ax_phi_dot.plot(t_s, phi_dot_rad_s, color="C1")
    ax_phi_dot.set_ylabel("phi_dot [rad/s]")
    ax_phi_dot.set_title("(b) wheels")
    ax_tau.plot(t_s, tau_Nm, color="C1", label="tau")
    if extra_tau is not None:
        label, values = extra_tau
        ax_tau.plot(t_s, values, color="C3", linestyle="--", linewidth=0.8, label=label)
        ax_tau.legend(loc="upper right", fontsize="small")
    ax_tau.set_ylabel("tau [N m]")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
        for t_mark, _ in marks:
            ax.axvline(t_mark, color="0.4", linestyle=":", linewidth=0.9)
    for ax in axes[1]:
        ax.set_xlabel("t [s]")
    for t_mark, label in marks:
        ax_theta.annotate(
            label,
            (t_mark, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -2),
            textcoords="offset points",
            va="top",
            fontsize="x-small",
            rotation=90,
        )
    out = Path(path)
    fig.savefig(out, dpi=110)
    return out
