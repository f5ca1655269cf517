"""Training-curve figures: one line per label, dashed where asked, the file written."""

import matplotlib.pyplot as plt
import numpy as np

from lab.plots import curves_figure, plot_curves


def test_the_named_curves_are_dashed_and_the_others_solid():
    curves = {"global": np.array([[0.2, 0.5], [0.4, 0.7]]), "local": np.array([[0.1, 0.3]])}
    fig = curves_figure(
        curves, title="t", xlabel="x", ylabel="y", dashed_curves=frozenset({"local"})
    )
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    assert lines["global"].get_linestyle() == "-"
    assert lines["local"].get_linestyle() == "--"
    np.testing.assert_allclose(lines["global"].get_ydata(), [0.3, 0.6])  # the seeds' mean
    plt.close(fig)


def test_plot_curves_writes_a_png(tmp_path):
    path = tmp_path / "figures" / "curve.png"
    plot_curves(path, {"a": np.array([1.0, 2.0])}, title="t", xlabel="x", ylabel="y")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
