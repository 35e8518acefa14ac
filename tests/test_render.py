"""The headless pictures: valid PNGs of sensible size that actually show something, written atomically."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from ctjax._base.render import render_error_maps, render_regions
from ctjax._demo import facegen as fg


@pytest.fixture(scope="module")
def rig():
    return fg.make_character_rig(0, "coarse")


def picture(path):
    img = imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.float32
    return img[..., :3]


def test_error_maps(rig, tmp_path):
    idx = [rig.names.index(n) for n in ("jawOpen", "mouthSmile_L", "eyeBlink_R")]
    truth = rig.shapes[idx]
    rng = np.random.default_rng(0)
    dt = truth + 0.3 * (rig.rest - truth)  # a prediction that misses 30 % of the motion
    ct = truth + 0.01 * rng.standard_normal(truth.shape)
    out = render_error_maps(tmp_path / "sub" / "errors.png", rig.triangles, truth, {"DT": dt, "CT": ct},
                            row_titles=["jawOpen", "mouthSmile_L", "eyeBlink_R"])  # fmt: skip
    assert out == tmp_path / "sub" / "errors.png"
    img = picture(out)
    h, w = img.shape[:2]
    assert 500 < h < 3000 and 400 < w < 3000 and h > w  # three rows of three panels and a colour bar
    assert img.std() > 0.1  # not blank
    assert len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 200  # shaded and coloured
    # the DT column (left) shows large errors, in the dark-red end of the colour map; CT's column does not
    third = w // 3
    redness = lambda a: ((a[..., 0] - a[..., 2]) > 0.5).mean()  # noqa: E731
    assert redness(img[:, :third]) > 5 * redness(img[:, third : 2 * third])
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["errors.png"]  # no temporary left over


def test_error_maps_single_shape_and_bad_input(rig, tmp_path):
    k = rig.names.index("jawOpen")
    out = render_error_maps(tmp_path / "one.png", rig.triangles, rig.shapes[k], {"DT": rig.rest}, vmax=2.0)
    assert picture(out).std() > 0.1
    with pytest.raises(ValueError, match="shape"):
        render_error_maps(tmp_path / "bad.png", rig.triangles, rig.shapes[:2], {"DT": rig.shapes[:3]})
    with pytest.raises(ValueError, match="row titles"):
        render_error_maps(tmp_path / "bad.png", rig.triangles, rig.shapes[:2], {"DT": rig.shapes[:2]}, row_titles=["a"])
    assert not (tmp_path / "bad.png").exists()


def test_error_maps_one_scale_per_row(rig, tmp_path):
    """With one ``vmax`` per row, a shape whose errors are 10x smaller is as red as the other; with one
    shared scale it is pale. The PNG gets the usual mode (0666 & ~umask), not mkstemp's 0600."""
    k = rig.names.index("jawOpen")
    truth = np.stack([rig.shapes[k]] * 2)
    miss = rig.rest - rig.shapes[k]
    pred = truth + np.stack([0.5 * miss, 0.05 * miss])  # row 1: the same error pattern, 10x smaller
    top = [float(np.linalg.norm(p - t, axis=-1).max()) for p, t in zip(pred, truth)]
    rows = {}
    for name, vmax in (("per_row", top), ("shared", None)):
        img = picture(render_error_maps(tmp_path / f"{name}.png", rig.triangles, truth, {"DT": pred}, vmax=vmax,
                                        title="test", bar_label="error"))
        h, w = img.shape[:2]
        red = ((img[..., 0] - img[..., 2]) > 0.4)[:, : w // 2]
        rows[name] = red[: h // 2].mean(), red[h // 2 :].mean()
    assert rows["per_row"][1] > 0.5 * rows["per_row"][0] > 0  # the small-error row is as visible
    assert rows["shared"][1] < 0.2 * rows["shared"][0]  # washed out on a shared scale
    import os
    import stat

    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE((tmp_path / "per_row.png").stat().st_mode) == 0o666 & ~mask
    with pytest.raises(ValueError, match="vmax"):
        render_error_maps(tmp_path / "bad.png", rig.triangles, truth, {"DT": pred}, vmax=[1.0])


def test_regions(rig, tmp_path):
    c = rig.rest[rig.triangles].mean(axis=1)
    levels = [((c[:, 0] > 0).astype(int) * 2 ** (n - 1) + (c[:, 1] * n).astype(int) % 2 ** (n - 1))
              for n in (1, 2, 3, 4)]
    out = render_regions(tmp_path / "regions.png", rig.rest, rig.triangles, levels)
    img = picture(out)
    h, w = img.shape[:2]
    assert w > 2.5 * h > 600  # four panels side by side
    assert img.std() > 0.1
    # more regions, more colours: the last panel has more distinct hues than the first
    quarters = [img[:, i * w // 4 : (i + 1) * w // 4] for i in range(4)]
    hues = [len(np.unique((q * 8).astype(np.uint8).reshape(-1, 3), axis=0)) for q in quarters]
    assert hues[3] > hues[0]
    with pytest.raises(ValueError):
        render_regions(tmp_path / "bad.png", rig.rest, rig.triangles, [np.zeros(3, int)])


@pytest.mark.parametrize("n_methods, vmax", [(1, None), (2, None), (1, [1.0, 2.0])])
def test_error_maps_colour_bar_label_inside_the_figure(rig, tmp_path, monkeypatch, n_methods, vmax):
    """The colour bar's label (and its tick labels) end inside the figure, with one or two methods and
    one scale per row (the one-method figure's label used to fall off its right edge)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from ctjax._base import render

    figures = []
    monkeypatch.setattr(render, "_save", lambda fig, path: figures.append(fig) or path)
    truth = rig.shapes[:2]
    render_error_maps(tmp_path / "e.png", rig.triangles, truth, {f"m{i}": rig.rest[None].repeat(2, 0)
                                                                  for i in range(n_methods)}, vmax=vmax)
    fig = figures[0]
    renderer = FigureCanvasAgg(fig).get_renderer()
    width = fig.get_figwidth() * fig.dpi
    bars = [ax for ax in fig.axes if ax.get_ylabel()]
    assert bars
    for ax in bars:
        assert ax.yaxis.label.get_window_extent(renderer).x1 <= width
        assert ax.get_tightbbox(renderer).x1 <= width
