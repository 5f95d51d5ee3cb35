import healpy as hp
import numpy as np
import pytest

pytest.importorskip("matplotlib")
import matplotlib.image as mpimg

from qubic_cl import plots
from qubic_cl.analysis.correlations import (
    angular_correlation,
    band_correlation_matrix,
    first_zero_crossing,
)
from qubic_cl.mapmaking.profiles import radial_profile
from qubic_cl.plots import triangle

NSIDE = 32
NPIX = hp.nside2npix(NSIDE)
CENTER = (316.0, -58.0)  # QUBIC field, galactic
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def disc_mask(radius, center=CENTER, nside=NSIDE):
    mask = np.zeros(hp.nside2npix(nside), bool)
    mask[hp.query_disc(nside, hp.ang2vec(*center, lonlat=True), np.radians(radius))] = True
    return mask


def check_png(path, tmp_path):
    assert path.exists() and path.stat().st_size > 0
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert img.shape[2] in (3, 4)
    # the atomic writer left nothing behind
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]
    return img


# ------------------------------------------------------------------------------ PNGs

def sky(rng, nrec=2):
    """Smooth synthetic IQU maps (nrec, 3, npix) [µK] and a noisy reconstruction."""
    inp = np.empty((nrec, 3, NPIX))
    for i in range(nrec):
        inp[i] = hp.synfast(np.ones((4, 3 * NSIDE)) * [[100.], [1.], [1.], [0.]],
                            NSIDE, new=True, fwhm=np.radians(3))
    out = inp + rng.normal(scale=0.2, size=inp.shape)
    return inp, out


def test_plot_maps(tmp_path, rng):
    inp, out = sky(rng)
    mask = disc_mask(12)
    path = plots.plot_maps(tmp_path / "maps.png", inp, out, CENTER, reso_arcmin=30,
                           xsize=60, nus=[140e9, 160e9], mask=mask,
                           titles=["band 1", "band 2"])
    img = check_png(path, tmp_path)
    assert img.shape[0] > img.shape[1]  # 6 rows x 3 columns


def test_plot_maps_single_band(tmp_path, rng):
    inp, out = sky(rng, nrec=1)
    path = plots.plot_maps(tmp_path / "one.png", inp[0], out[0], CENTER, xsize=40,
                           nus=[150.0])
    check_png(path, tmp_path)
    with pytest.raises(ValueError):
        plots.plot_maps(tmp_path / "bad.png", inp, out[:, :2], CENTER)
    assert not (tmp_path / "bad.png").exists()


def test_plot_radial_profile(tmp_path, rng):
    res1 = rng.normal(size=(3, NPIX))
    res2 = rng.normal(size=(2, 3, NPIX)) * 0.3
    mask = disc_mask(20)
    profiles = {"QUBIC only": radial_profile(res1, CENTER, mask=mask, nbins=10, rmax=25),
                "QUBIC + external data": radial_profile(res2, CENTER, mask=mask, nbins=10,
                                                        rmax=25)}
    path = plots.plot_radial_profile(tmp_path / "profile.png", profiles)
    check_png(path, tmp_path)


def test_plot_convergence(tmp_path):
    res = list(10.0 ** -np.linspace(0, 6, 30))
    path = plots.plot_convergence(tmp_path / "a.png", res, tol=1e-6)
    img_a = check_png(path, tmp_path)
    path.unlink()
    hist = [{"residual": r, "time": 0.1 * k} for k, r in enumerate(res)]
    path = plots.plot_convergence(tmp_path / "b.png", hist)
    img_b = check_png(path, tmp_path)
    assert img_b.shape[1] > img_a.shape[1]  # a second panel vs time
    path.unlink()
    path = plots.plot_convergence(tmp_path / "c.png", {"no precond": res,
                                                        "diag precond": res[::2]})
    check_png(path, tmp_path)


def test_plot_correlation_matrix(tmp_path, rng):
    a = rng.normal(size=(6, 200))
    corr = np.corrcoef(a)
    path = plots.plot_correlation_matrix(tmp_path / "corr.png", corr,
                                         [f"ν{i}" for i in range(6)], title="noise")
    check_png(path, tmp_path)
    with pytest.raises(ValueError):
        plots.plot_correlation_matrix(tmp_path / "x.png", corr, ["a"])


def test_correlation_figures(tmp_path):
    """C(θ) and the Stokes × sub-band matrix of qubic_cl.analysis.correlations, drawn."""
    nside = 64
    npix = hp.nside2npix(nside)
    disc = np.zeros(npix, bool)
    disc[hp.query_disc(nside, hp.ang2vec(0.0, -57.0, lonlat=True), np.radians(20))] = True
    rng = np.random.default_rng(16)
    maps = rng.standard_normal((2, 3, npix))
    theta, C, err = angular_correlation(maps, disc, nbins=8, theta_max_deg=8)
    p = plots.plot_angular_correlation(tmp_path / "c.png", theta, C.reshape(6, -1),
                                       [f"{s} {i}" for i in range(2) for s in "IQU"],
                                       err=err.reshape(6, -1),
                                       zeros=first_zero_crossing(theta, C.reshape(6, -1)))
    assert p.read_bytes()[:8] == PNG_SIGNATURE
    R, labels, _ = band_correlation_matrix(maps[None].repeat(3, 0) +
                                           rng.standard_normal((3, 2, 3, npix)), disc)
    p = plots.plot_band_correlation_matrix(tmp_path / "R.png", R, labels)
    assert p.read_bytes()[:8] == PNG_SIGNATURE
    assert not list(tmp_path.glob(".*.part"))


def test_plot_bb_spectra(tmp_path, rng):
    ell = np.array([50.0, 80.0, 110.0])
    D = rng.normal(size=(2, 2, 3))
    path = plots.plot_bb_spectra(tmp_path / "bb.png", ell, {"maps": D, "residuals": D / 2},
                                 ["150 GHz", "220 GHz"])
    check_png(path, tmp_path)
    with pytest.raises(ValueError, match="spectra 'x'"):
        plots.plot_bb_spectra(tmp_path / "bad.png", ell, {"x": D[:, :, :2]}, ["a", "b"])
    assert not (tmp_path / "bad.png").exists()


def test_plot_beta_history(tmp_path):
    path = plots.plot_beta_history(tmp_path / "beta.png", [1.54, 1.64, 1.40, 1.539],
                                   [0.9, 0.95, 1.1, 0.8999], beta_fit=1.539, beta_true=1.54)
    check_png(path, tmp_path)
    with pytest.raises(ValueError, match="one value per outer step"):
        plots.plot_beta_history(tmp_path / "bad.png", [1.5, 1.6], [0.9])
    assert not (tmp_path / "bad.png").exists()


def test_package_exports_every_figure():
    names = {"plot_maps", "plot_radial_profile", "plot_convergence", "plot_bb_spectra",
             "plot_bb_data_model", "plot_triangle", "plot_correlation_matrix",
             "plot_angular_correlation", "plot_band_correlation_matrix", "plot_reconstruction",
             "plot_scan", "plot_beta_history"}
    assert set(plots.__all__) == names
    assert all(callable(getattr(plots, n)) for n in names)


def test_ghz_label():
    from qubic_cl.instrument.bands import ghz_label
    assert ghz_label(137e9) == "137.0 GHz"   # Hz
    assert ghz_label(148.04) == "148.0 GHz"  # GHz


def test_overwrites_existing_file(tmp_path):
    p = tmp_path / "c.png"
    p.write_bytes(b"old")
    plots.plot_convergence(p, [1.0, 0.1, 0.01])
    check_png(p, tmp_path)


def test_png_permissions_follow_umask(tmp_path):
    import os
    umask = os.umask(0o022)
    try:
        p = plots.plot_convergence(tmp_path / "perm.png", [1.0, 0.5])
    finally:
        os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o644


# -------------------------------------------------------------------- triangle plot

def chain(rng, nsamples=4000):
    cov = np.array([[1e-4, 2e-3, -1e-4], [2e-3, 0.25, 0.01], [-1e-4, 0.01, 0.0025]])
    return rng.multivariate_normal([0.01, 10.0, -0.42], cov, size=nsamples), cov


@pytest.fixture
def triangle_figures(monkeypatch):
    """The figures plot_triangle hands to save_png (still written)."""
    figs = []
    save = triangle.save_png

    def keep(fig, path):
        figs.append(fig)
        return save(fig, path)
    monkeypatch.setattr(triangle, "save_png", keep)
    return figs


def grid(fig):
    """{(row, column): axes} of a triangle figure."""
    return {(ax.get_subplotspec().rowspan.start, ax.get_subplotspec().colspan.start): ax
            for ax in fig.axes}


def colored(artists, color):
    from matplotlib.colors import same_color
    return [a for a in artists if same_color(np.atleast_2d(
        a.get_color() if hasattr(a, "get_xydata") else a.get_edgecolor())[0], color)]


def vlines(ax, color=triangle.COLOR_TRUTH):
    return sorted(float(ln.get_xdata()[0]) for ln in colored(ax.lines, color)
                  if len(ln.get_xdata()) == 2 and ln.get_xdata()[0] == ln.get_xdata()[1])


def hlines(ax, color=triangle.COLOR_TRUTH):
    return sorted(float(ln.get_ydata()[0]) for ln in colored(ax.lines, color)
                  if len(ln.get_ydata()) == 2 and ln.get_ydata()[0] == ln.get_ydata()[1])


def test_plot_triangle_three_parameters(tmp_path, rng, triangle_figures):
    import matplotlib
    from matplotlib import pyplot as plt
    x, cov = chain(rng)
    path = plots.plot_triangle(tmp_path / "tri.png", x, ["r", "A_d", "alpha_d"],
                               truths=[0.0, 10.0, None], fisher_cov=cov, title="chain")
    img = check_png(path, tmp_path)
    assert abs(img.shape[0] - img.shape[1]) < 0.2 * img.shape[1]   # a square grid
    fig, = triangle_figures
    axes = grid(fig)
    assert sorted(axes) == [(i, j) for i in range(3) for j in range(i + 1)]   # n(n+1)/2
    assert fig.get_suptitle() == "chain"
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["MCMC", "Fisher"]
    # LaTeX labels: x below, y on the left; diagonal titles "label = mean ± 68 %"
    assert [axes[2, j].get_xlabel() for j in range(3)] == ["$r$", "$A_d$", r"$\alpha_d$"]
    assert [axes[i, 0].get_ylabel() for i in (1, 2)] == ["$A_d$", r"$\alpha_d$"]
    for i, lab in enumerate(["r", "A_d", r"\alpha_d"]):
        assert axes[i, i].get_title().startswith(f"${lab} = ")
    # truths: r = 0 in column 0, A_d = 10 in column 1 and row 1; none for alpha_d
    for (i, j), ax in axes.items():
        assert vlines(ax) == [[0.0], [10.0], []][j]
        assert hlines(ax) == ([] if i == j else [[], [10.0], []][i])
    # the chain (black) and the Fisher Gaussian (blue) on every panel: 1-d densities on
    # the diagonal, 68 % and 95 % contours below it
    for (i, j), ax in axes.items():
        for color in (triangle.COLOR_CHAIN, triangle.COLOR_FISHER):
            if i == j:
                assert len([ln for ln in colored(ax.lines, color)
                            if len(ln.get_xdata()) > 100]) == 1
            else:
                cs, = colored(ax.collections, color)
                assert len(cs.levels) == 2
    # the Fisher density peaks at the truth where given (r), else at the sample mean
    for k, c in ((0, 0.0), (2, x[:, 2].mean())):
        ln, = colored(axes[k, k].lines, triangle.COLOR_FISHER)
        xs, ys = np.asarray(ln.get_xdata()), np.asarray(ln.get_ydata())
        assert xs[np.argmax(ys)] == pytest.approx(c, abs=0.05 * np.sqrt(cov[k, k]))
    assert matplotlib.get_backend().lower() == "agg"
    assert plt.get_fignums() == []                      # getdist's pyplot figure closed


def test_plot_triangle_without_truths_nor_fisher(tmp_path, rng, triangle_figures):
    x, _ = chain(rng)
    path = plots.plot_triangle(tmp_path / "plain.png", x, ["a", "b_1", "c d"])
    check_png(path, tmp_path)
    fig, = triangle_figures
    axes = grid(fig)
    assert len(axes) == 6 and not fig.legends and fig.get_suptitle() == ""
    # names outside the likelihood's are shown as given (upright)
    assert [axes[2, j].get_xlabel() for j in range(3)] == [
        r"$\mathrm{a}$", r"$\mathrm{b\_1}$", r"$\mathrm{c\ d}$"]
    for ax in axes.values():
        assert not colored(ax.lines, triangle.COLOR_TRUTH)
        assert not colored(ax.lines + ax.collections, triangle.COLOR_FISHER)


def test_plot_triangle_shows_a_truth_outside_the_chain(tmp_path, rng, triangle_figures):
    x, _ = chain(rng)
    plots.plot_triangle(tmp_path / "far.png", x, ["r", "A_d", "alpha_d"],
                        truths=[0.2, None, np.nan])
    axes = grid(triangle_figures[0])
    lo, hi = axes[2, 0].get_xlim()
    assert lo < x[:, 0].min() and hi > 0.2                 # widened to the truth
    assert vlines(axes[0, 0]) == [0.2]


def test_plot_triangle_one_parameter(tmp_path, rng, triangle_figures):
    x, cov = chain(rng)
    for k, samples in enumerate((x[:, :1], x[:, 0])):   # (nsamples, 1) and (nsamples,)
        path = plots.plot_triangle(tmp_path / f"one{k}.png", samples, ["r"],
                                   truths=[0.0], fisher_cov=cov[:1, :1])
        check_png(path, tmp_path)
        path.unlink()
        ax, = triangle_figures[k].axes
        assert vlines(ax) == [0.0] and ax.get_xlabel() == "$r$"
        assert colored(ax.lines, triangle.COLOR_FISHER)


def test_plot_triangle_fixed_parameters(tmp_path, rng, triangle_figures):
    x, cov = chain(rng)
    x[:, 1] = 5.0                      # A_d does not vary: no distribution to draw
    path = plots.plot_triangle(tmp_path / "fixed.png", x, ["r", "A_d", "alpha_d"],
                               truths=[0.0, 5.0, -0.42], fisher_cov=cov, title="t")
    check_png(path, tmp_path)
    fig = triangle_figures[0]
    axes = grid(fig)
    assert sorted(axes) == [(0, 0), (1, 0), (1, 1)]
    assert axes[1, 0].get_xlabel() == "$r$" and axes[1, 1].get_xlabel() == r"$\alpha_d$"
    assert fig.get_suptitle() == "t\nfixed in the chain: $A_d$ = 5"
    assert colored(axes[1, 0].collections, triangle.COLOR_FISHER)
    path.unlink()
    # a chain in which nothing varies: a figure that says so
    path = plots.plot_triangle(tmp_path / "const.png", np.full((50, 1), 2.0), ["r"])
    check_png(path, tmp_path)
    fig = triangle_figures[1]
    assert not fig.axes and [t.get_text() for t in fig.texts] == ["fixed in the chain: $r$ = 2"]


def test_plot_triangle_is_quiet_and_writes_only_its_png(tmp_path):
    """getdist prints its loading ("Removed no burn in") and may keep a cache or a
    configuration under $HOME: nothing on stdout, nothing but the PNG written."""
    import os
    import subprocess
    import sys

    import matplotlib
    home, out = tmp_path / "home", tmp_path / "out"
    home.mkdir()
    out.mkdir()
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("XDG_", "GETDIST"))}
    env.update(HOME=str(home), MPLCONFIGDIR=matplotlib.get_cachedir(), OMP_NUM_THREADS="1")
    code = ("import numpy as np\n"
            "from qubic_cl.plots import plot_triangle\n"
            "x = np.random.default_rng(1).normal(size=(400, 2))\n"
            f"plot_triangle({str(out / 't.png')!r}, x, ['r', 'A_d'], truths=[0, 0],\n"
            "              fisher_cov=np.eye(2))\n")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout == ""
    assert list(home.iterdir()) == []
    assert [p.name for p in out.iterdir()] == ["t.png"]


@pytest.mark.parametrize("names, shape, kwargs, match", [
    (["r", "A_d"], (100, 3), {}, r"samples must be \(nsamples, nparams = 2\)"),
    (["r", "A_d", "alpha_d", "beta_d"], (100, 3), {}, "nparams = 4"),
    (["r", "A_d", "alpha_d"], (100,), {}, "samples must be"),
    (["r", "A_d", "alpha_d"], (2, 100, 3), {}, "samples must be"),
    ([], (100, 3), {}, "at least one"),
    (["r", "A_d", "alpha_d"], (19, 3), {}, "at least 20 samples"),
    (["r", "A_d", "alpha_d"], (100, 3), {"truths": [0.0, 1.0]}, "truths must have 3"),
    (["r", "A_d", "alpha_d"], (100, 3), {"fisher_cov": np.eye(2)}, r"fisher_cov must be \(3, 3\)"),
    (["r", "A_d", "alpha_d"], (100, 3), {"fisher_cov": np.diag([1.0, 0.0, 1.0])},
     "diagonal"),
    (["r", "A_d", "alpha_d"], (100, 3), {"fisher_cov": np.triu(np.ones((3, 3)))},
     "not symmetric"),
    (["r", "A_d", "alpha_d"], (100, 3), {"fisher_cov": np.full((3, 3), np.nan)},
     "fisher_cov: non-finite"),
])
def test_plot_triangle_rejects_bad_input(tmp_path, rng, names, shape, kwargs, match):
    with pytest.raises(ValueError, match=match):
        plots.plot_triangle(tmp_path / "bad.png", rng.normal(size=shape), names, **kwargs)
    assert not (tmp_path / "bad.png").exists()


def test_plot_triangle_rejects_non_finite_samples(tmp_path, rng):
    x, _ = chain(rng, 100)
    x[5, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        plots.plot_triangle(tmp_path / "bad.png", x, ["r", "A_d", "alpha_d"])
    assert list(tmp_path.iterdir()) == []


def test_plot_bb_data_model(tmp_path):
    from qubic_cl.plots import plot_bb_data_model
    ell = np.array([50.0, 80.0, 110.0])
    d = np.ones((3, 3))
    p = plot_bb_data_model(tmp_path / "dm.png", ell, d, 0.1 * d, d, ["a×a", "a×b", "b×b"])
    assert p.is_file() and p.stat().st_size > 0
    with pytest.raises(ValueError, match="err: expected"):
        plot_bb_data_model(tmp_path / "bad.png", ell, d, d[:, :2], d, ["a×a", "a×b", "b×b"])
    assert not (tmp_path / "bad.png").exists()
