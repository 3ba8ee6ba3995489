"""Paper-style figures and tables from cycle records (one records array per controller).

- :func:`write_figures` -> PNGs like the paper's Figs. 6-9: Cartesian errors over the run and
  zoomed on 11-14 s, estimated m_tp / I_tp with their lumped values, torques zoomed on 11-14 s.
- :func:`rmse_rows` / :func:`markdown_table` -> Tables 3/4: RMSE_xy [m], RMSE_alpha [deg] per
  controller and the change relative to the baseline (DCAL when present).
- :func:`write_report` -> both, plus ``report.md`` linking them.

Errors plotted and tabulated are pose - pose_d, with pose the forward kinematics of the
measured joint angles (see :mod:`rt_controller.telemetry.metrics`).

matplotlib is imported by the two functions that draw: it is slow to import, and this
module is loaded by every ``edcal --help`` (through ``edcal report``) and by the tables,
which need no figure.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from rt_controller.telemetry.metrics import change_percent, rmse_alpha_deg, rmse_xy_m

ZOOM_S = (11.0, 14.0)
_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")


def _check_runs(runs: Mapping[str, np.ndarray]) -> None:
    if not runs:
        raise ValueError("no runs to report on")
    for name, recs in runs.items():
        names = getattr(getattr(recs, "dtype", None), "names", None) or ()
        missing = [f for f in ("time", "pose", "pose_d") if f not in names]
        if missing:
            raise ValueError(f"run {name!r} has no {', '.join(missing)} column(s); pass cycle records")
        if len(recs) == 0:
            raise ValueError(f"run {name!r} has no cycles")


def pick_baseline(names: Sequence[str]) -> str:
    """The run the others are compared to: ``dcal`` if present (the paper's baseline), else the first."""
    for n in names:
        if n.lower() == "dcal":
            return n
    return names[0]


def rmse_rows(runs: Mapping[str, np.ndarray], *, baseline: str | None = None) -> list[dict]:
    """Per run: ``controller, cycles, rmse_xy_m, rmse_alpha_deg`` and the signed change in percent
    relative to ``baseline`` (``None`` for the baseline itself)."""
    _check_runs(runs)
    names = list(runs)
    base = baseline if baseline is not None else pick_baseline(names)
    if base not in runs:
        raise ValueError(f"baseline {base!r} is not one of the runs {names}")
    vals = {n: (rmse_xy_m(r["pose"], r["pose_d"]), rmse_alpha_deg(r["pose"], r["pose_d"])) for n, r in runs.items()}
    bxy, ba = vals[base]
    rows = []
    for n in names:
        xy, a = vals[n]
        rows.append({
            "controller": n,
            "cycles": int(len(runs[n])),
            "rmse_xy_m": xy,
            "rmse_alpha_deg": a,
            "baseline": base,
            "change_xy_percent": None if n == base else change_percent(xy, bxy),
            "change_alpha_percent": None if n == base else change_percent(a, ba),
        })
    return rows


def _fmt_change(v: float | None) -> str:
    if v is None:
        return ""
    if isinstance(v, float) and math.isnan(v):
        return " (n/a)"
    return f" ({v:+.1f} %)"


def markdown_table(rows: Sequence[Mapping], *, scenario: str | None = None) -> str:
    """Table 3/4 style: one line per controller; changes are relative to the baseline
    (negative = lower error than the baseline)."""
    base = rows[0]["baseline"] if rows else ""
    title = f"Tracking criteria, scenario {scenario}" if scenario else "Tracking criteria"
    out = [
        f"**{title}** (eq. 53, 54; change relative to {base}, negative = smaller error)",
        "",
        "| controller | cycles | RMSE_xy [m] | RMSE_alpha [deg] |",
        "|---|---:|---:|---:|",
    ]
    for r in rows:
        out.append(
            f"| {r['controller']} | {r['cycles']} | {r['rmse_xy_m']:.4e}{_fmt_change(r['change_xy_percent'])} "
            f"| {r['rmse_alpha_deg']:.3e}{_fmt_change(r['change_alpha_percent'])} |"
        )
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- figures
def _figure(nrows: int, title: str, height_per_row: float = 2.2):
    from matplotlib.figure import Figure  # deferred: see the module docstring

    fig = Figure(figsize=(9.0, 0.8 + height_per_row * nrows), layout="constrained")
    axes = fig.subplots(nrows, 1, sharex=True, squeeze=False)[:, 0]
    fig.suptitle(title)
    return fig, axes


def _save(fig, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # deferred: see the module docstring

    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def _window(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (t >= lo) & (t <= hi)


def _zoom_range(runs: Mapping[str, np.ndarray], zoom: tuple[float, float]) -> tuple[float, float, str]:
    """The zoom window, or the last 3 s of the shortest run if the run does not reach it."""
    t_end = min(float(r["time"][-1]) for r in runs.values())
    lo, hi = zoom
    if t_end >= hi:
        return lo, hi, f"zoom {lo:g}-{hi:g} s"
    lo2 = max(0.0, t_end - (hi - lo))
    return lo2, t_end, f"zoom {lo2:.3g}-{t_end:.3g} s (the run ends before {hi:g} s)"


def _envelope(t: np.ndarray, y: np.ndarray, max_points: int = 8000) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation for long runs: every peak stays visible, the PNG stays quick."""
    n = len(t)
    if n <= max_points:
        return t, y
    bins = max_points // 2
    m = (n // bins) * bins
    tb = t[:m].reshape(bins, -1)
    yb = y[:m].reshape(bins, -1)
    lo, hi = yb.argmin(axis=1), yb.argmax(axis=1)
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    rows = np.arange(bins)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).reshape(-1)
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).reshape(-1)
    return tt, yy


def _plot_errors(runs, axes, mask_fn) -> None:
    labels = ("e_x [mm]", "e_y [mm]", "e_alpha [deg]")
    for (name, r), color in zip(runs.items(), _COLORS):
        m = mask_fn(r["time"])
        t = r["time"][m]
        e = r["pose"][m] - r["pose_d"][m]
        series = (e[:, 0] * 1e3, e[:, 1] * 1e3, np.degrees(e[:, 2]))
        for ax, y in zip(axes, series):
            ax.plot(*_envelope(t, y), color=color, lw=0.8, label=name)
    for ax, lab in zip(axes, labels):
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("time [s]")


def write_figures(
    runs: Mapping[str, np.ndarray],
    meta: Mapping | None,
    out_dir: str | Path,
    *,
    zoom: tuple[float, float] = ZOOM_S,
    prefix: str = "",
) -> list[Path]:
    """Write the paper-style PNGs for runs of one scenario; returns their paths.

    ``runs``: controller name -> cycle records (``empty_records`` dtype). ``meta``: the run header
    (``theta_lumped`` gives the reference lines of the parameter figure; ``scenario`` the titles).
    """
    _check_runs(runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    scen = f" ({meta['scenario']})" if meta.get("scenario") else ""
    paths: list[Path] = []

    fig, axes = _figure(3, f"Cartesian tracking errors{scen} (cf. Fig. 6)")
    _plot_errors(runs, axes, lambda t: np.ones(len(t), bool))
    paths.append(_save(fig, out / f"{prefix}fig6_cartesian_errors.png"))

    lo, hi, zlabel = _zoom_range(runs, zoom)
    fig, axes = _figure(3, f"Cartesian tracking errors{scen}, {zlabel} (cf. Fig. 7)")
    _plot_errors(runs, axes, lambda t: _window(t, lo, hi))
    paths.append(_save(fig, out / f"{prefix}fig7_cartesian_errors_zoom.png"))

    if all("theta_hat" in r.dtype.names for r in runs.values()):
        fig, axes = _figure(2, f"Estimated parameters{scen} (cf. Fig. 8)")
        for (name, r), color in zip(runs.items(), _COLORS):
            axes[0].plot(*_envelope(r["time"], r["theta_hat"][:, 0]), color=color, lw=1.0, label=f"{name} estimate")
            axes[1].plot(*_envelope(r["time"], r["theta_hat"][:, 1]), color=color, lw=1.0, label=f"{name} estimate")
        lumped = meta.get("theta_lumped")
        if lumped is not None:
            for ax, v, lab in zip(axes, lumped, ("m_tp", "I_tp")):
                ax.axhline(float(v), color="k", ls="--", lw=1.0, label=f"lumped {lab} = {float(v):.5g}")
        axes[0].set_ylabel("m_tp [kg]")
        axes[1].set_ylabel("I_tp [kg m^2]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(loc="lower right")
        axes[-1].set_xlabel("time [s]")
        paths.append(_save(fig, out / f"{prefix}fig8_estimated_parameters.png"))

    if all("torque" in r.dtype.names for r in runs.values()):
        fig, axes = _figure(4, f"Control inputs after projection{scen}, {zlabel} (cf. Fig. 9)", 1.8)
        for (name, r), color in zip(runs.items(), _COLORS):
            m = _window(r["time"], lo, hi)
            for j, ax in enumerate(axes):
                ax.plot(*_envelope(r["time"][m], r["torque"][m, j]), color=color, lw=0.8, label=name)
        for j, ax in enumerate(axes):
            ax.set_ylabel(f"Gamma*_{j + 1} [N m]")
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("time [s]")
        paths.append(_save(fig, out / f"{prefix}fig9_torques_zoom.png"))
    return paths


# ----------------------------------------------------------------------------- report
def _scenario_of(meta: Mapping | None) -> str:
    return str((meta or {}).get("scenario") or "run")


def write_report(
    runs: Mapping[str, np.ndarray],
    metas: Mapping[str, Mapping] | None,
    out_dir: str | Path,
    *,
    zoom: tuple[float, float] = ZOOM_S,
) -> dict:
    """Figures and tables for any number of runs; runs are grouped by their meta's scenario
    (one table and one set of figures per scenario). Writes ``report.md`` and ``report.json``
    into ``out_dir`` and returns the JSON content."""
    _check_runs(runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metas = dict(metas or {})
    groups: dict[str, dict[str, np.ndarray]] = {}
    for name, recs in runs.items():
        groups.setdefault(_scenario_of(metas.get(name)), {})[name] = recs
    result: dict = {"scenarios": [], "figures": [], "report": str(out / "report.md")}
    md = ["# edcal report", ""]
    for scen, group in groups.items():
        rows = rmse_rows(group)
        first_meta = metas.get(next(iter(group))) or {}
        prefix = "" if len(groups) == 1 else f"{scen}_"
        figs = write_figures(group, {**first_meta, "scenario": scen}, out, zoom=zoom, prefix=prefix)
        md.append(markdown_table(rows, scenario=scen))
        for f in figs:
            md.append(f"![{f.stem}]({f.name})")
        md.append("")
        result["scenarios"].append({"scenario": scen, "table": rows, "figures": [str(f) for f in figs]})
        result["figures"].extend(str(f) for f in figs)
    (out / "report.md").write_text("\n".join(md))
    (out / "report.json").write_text(json.dumps(result, indent=1, allow_nan=True))
    return result
