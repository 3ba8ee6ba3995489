"""Figures a reader can compare with the paper's: DCAL and EDCAL told apart, the paper's legend
order, Fig. 8 with the lumped and best-fit values, the payload figures numbered 10-13, and
zoom windows drawn to their edges."""

from __future__ import annotations

import numpy as np

from test_telemetry_report import run_with_errors
from tools.report import _envelope, _window, figure_numbers, parameters_figure, run_styles, write_figures


def test_payload_figures_are_numbered_like_the_papers(tmp_path):
    runs = {"dcal": run_with_errors(2000, 3e-4, 4e-4, 0.04), "edcal": run_with_errors(2000, 2e-4, 3e-4, 0.03)}
    names = sorted(p.name for p in write_figures(runs, {"scenario": "payload", "theta_lumped": [6.111, 0.041865]}, tmp_path))
    assert names == ["fig10_cartesian_errors.png", "fig11_cartesian_errors_zoom.png",
                     "fig12_estimated_parameters.png", "fig13_torques_zoom.png"]
    assert figure_numbers("nominal") == (6, 7, 8, 9) and figure_numbers(None) == (6, 7, 8, 9)


def test_dcal_and_edcal_differ_in_colour_and_line_style_in_the_papers_order():
    styles = run_styles(["edcal", "pd", "dcal"])
    assert [label for _n, label, _s in styles] == ["DCAL", "EDCAL", "PD"]
    (_, _, dcal), (_, _, edcal) = styles[0], styles[1]
    assert dcal["color"] != edcal["color"] and dcal["ls"] != edcal["ls"]
    assert [label for _n, label, _s in run_styles(["edcal payload", "dcal payload"])] == ["DCAL payload", "EDCAL payload"]
    other = run_styles(["mine", "theirs"])
    assert other[0][2]["ls"] != other[1][2]["ls"]


def test_fig8_shows_the_lumped_and_the_best_fit_values():
    runs = {"edcal": run_with_errors(500, 3e-4, 4e-4, 0.04), "dcal": run_with_errors(500, 3e-4, 4e-4, 0.04)}
    fig = parameters_figure(runs, {"theta_lumped": [2.111, 0.016865], "theta_effective": [1.8804, 0.014005]})
    m_legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    i_legend = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
    assert m_legend == ["DCAL estimate", "EDCAL estimate", "lumped m_tp = 2.11 kg", "best fit m_tp = 1.88 kg"]
    assert i_legend[2:] == ["lumped I_tp = 0.0169 kg m^2", "best fit I_tp = 0.0140 kg m^2"]


def test_zoom_windows_and_decimated_lines_reach_their_edges():
    t = np.arange(30_001) * 1e-4 + 11.0  # 3 s at 10 kHz: decimated
    y = np.sin(40 * t)
    y[-5] = 7.0  # an extreme in the samples that do not fill a bin
    tt, yy = _envelope(t, y)
    assert tt[0] == t[0] and tt[-1] == t[-1] and yy.max() == 7.0 and yy.min() == y.min()
    assert np.all(np.diff(tt) >= 0)
    full = np.arange(200_000) * 1e-4
    m = _window(full, 11.0, 14.0)
    assert full[m][0] < 11.0 <= full[m][1] and full[m][-2] <= 14.0 < full[m][-1]
