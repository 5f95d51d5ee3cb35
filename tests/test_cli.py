"""The qubic-cl console script end to end on small configurations."""
import json
import os
import signal
import socket
import time

import healpy as hp
import numpy as np
import pytest

from qubic_cl import cli
from qubic_cl.cli import main
from qubic_cl.config import SimulationConfig
from qubic_cl.io import load_tod
from qubic_cl.pointing_io import load_pointing

SMALL = ["--set", "nside=32", "--set", "pointing.npointings=60", "--set", "bands.nsub=2",
         "--set", "instrument.ndet=40", "--quiet"]


def test_devices(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "*" in out and "PYOPENCL_CTX" in out
    assert "kernels:" in out and "vector width" in out        # the width and why


def test_init_writes_default(tmp_path, capsys):
    path = tmp_path / "c.toml"
    assert main(["init", str(path)]) == 0
    assert SimulationConfig.from_toml(path) == SimulationConfig()
    assert main(["init", str(path)]) == 2          # refuses to overwrite
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize("signame, status", [("SIGTERM", 143), ("SIGHUP", 129)])
def test_a_termination_signal_ends_a_command_like_ctrl_c(tmp_path, capsys, monkeypatch,
                                                          signame, status):
    """SIGTERM and SIGHUP during a command: one ``interrupted`` line, status 128 + the
    signal's number, the file not written; the earlier handlers are back afterwards."""
    sig = getattr(signal, signame, None)
    if sig is None:
        pytest.skip(f"no {signame} on this platform")
    before = signal.getsignal(sig)

    def killed(path, text):
        os.kill(os.getpid(), sig)
        time.sleep(5)                      # the handler raises before this ends

    monkeypatch.setattr(cli, "save_text", killed)
    assert main(["init", str(tmp_path / "c.toml")]) == status
    err = capsys.readouterr().err
    assert err.startswith(f"interrupted by {signame}:") and len(err.splitlines()) == 1
    assert not (tmp_path / "c.toml").exists() and signal.getsignal(sig) is before


def test_simulate_writes_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--out", str(out)] + SMALL) == 0
    tod = load_tod(out / "tod.h5")
    assert set(tod) == {150, 220}
    for band, d in tod.items():
        assert d["tod"].shape == (40, 60) and np.all(np.isfinite(d["tod"]))
        assert np.array_equal(d["detector_index"], np.arange(40))
        assert d["attrs"]["band"] == band and d["nu"].shape == (2,)
        assert np.all(d["sigma"] > 0)
    p = load_pointing(out / "pointing.h5")
    assert p.nsamp == 60
    cov = hp.read_map(out / "coverage_150.fits")
    assert np.isclose(cov.max(), 1.0)
    sub = np.array(hp.read_map(out / "submaps_220.fits", field=None))
    true = np.array(hp.read_map(out / "true_maps_220.fits", field=None))
    assert sub.shape == (6, 12 * 32 ** 2) and true.shape == (3, 12 * 32 ** 2)
    assert np.allclose(true, sub.reshape(2, 3, -1).mean(axis=0), rtol=1e-5, atol=1e-4)
    cfg = SimulationConfig.from_toml(out / "config.toml")
    assert cfg.nside == 32 and cfg.instrument.ndet == 40
    assert not list(out.glob(".*.part"))
    text = capsys.readouterr().out
    assert "patch: centre" in text and "wrote:" in text
    # a second run refuses to overwrite, before computing anything
    assert main(["simulate", "--out", str(out)] + SMALL) == 2
    assert "exists" in capsys.readouterr().err


def test_dry_run_writes_nothing(tmp_path, capsys):
    out = tmp_path / "dry"
    assert main(["simulate", "--out", str(out), "--dry-run"] + SMALL) == 0
    text = capsys.readouterr().out
    assert "estimate" in text and "peak evaluations" in text
    assert "measured now" in text and "Hᵀ" in text      # the kernels timed on this device
    assert "kernels: " in text and "vector width" in text
    assert not out.exists()


def test_paper_preset(tmp_path, capsys):
    """init --paper writes the paper-era production settings of spec 9.2 (the paper-era
    column, gotchas 3 and 4); --dry-run of run --paper gives its cost and writes
    nothing; the presets exclude each other and a config file."""
    path = tmp_path / "paper.toml"
    assert main(["init", str(path), "--paper"]) == 0
    cfg = SimulationConfig.from_toml(path)
    assert cfg.nside == 256 and cfg.bands.bands == [150, 220]
    assert cfg.pointing.strategy == "repeat" and cfg.pointing.nhwp_angles == 3
    assert cfg.bands.nsub == 6 and cfg.instrument.kmax == 8
    assert cfg.instrument.fraction == 1.0 and cfg.mapmaking.coverage_cut == 0.15
    assert cfg.mapmaking.maxiter == 100 and cfg.noise.effective_duration == 3.0
    assert cfg.noise.detector_nep == 4.7e-17 and cfg.analysis.covariance == "paper"
    assert cfg.analysis.nreal == 20 and cfg.analysis.mask_cut == 0.2
    capsys.readouterr()
    out = tmp_path / "dry"
    assert main(["run", "--paper", "--out", str(out), "--dry-run", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "repeat pointing (4998 samples)" in text and "nsub 6/band" in text
    assert "PCG ~" in text and "at most 100 iterations" in text
    assert not out.exists()
    assert main(["forecast", "--paper", "--small"]) == 2
    assert main(["run", str(path), "--paper", "--dry-run"]) == 2
    assert "give one of" in capsys.readouterr().err


def test_paper_preset_frequencies():
    """The preset's sub-bands are the spec's paper-era ones: the reference's nsub 12 counts
    both bands (spec 4.2), so 6 trapezoid nodes per band, and its reconstructed
    frequencies for nrec 2 and 4 in all (spec 4.3)."""
    from qubic_cl.instrument.bands import sub_bands
    from qubic_cl.workflows.cases import paper_config
    b = paper_config().bands
    assert b.rule == "trapezoid"
    nodes = sub_bands(150, b.nsub, 1, b.rule).nu / 1e9
    assert nodes[0] == pytest.approx(131.25) and nodes[-1] == pytest.approx(168.75)
    for nrec, expected in ((1, [149.3724, 219.0795]),
                           (2, [138.1319, 160.6129, 202.5934, 235.5656])):
        got = np.concatenate([sub_bands(band, b.nsub, nrec, b.rule).nu_rec / 1e9
                              for band in b.bands])
        assert np.allclose(got, expected, atol=1e-4)


def test_config_file(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("nside = 16\n[pointing]\nstrategy = 'repeat'\nnpointings = 30\n"
                   "[bands]\nbands = [150]\nnsub = 2\n[instrument]\nndet = 10\n"
                   "[noise]\nenabled = false\n")
    out = tmp_path / "run"
    assert main(["simulate", str(cfg), "--out", str(out), "--quiet"]) == 0
    tod = load_tod(out / "tod.h5")
    assert set(tod) == {150} and tod[150]["tod"].shape == (10, 30)


@pytest.mark.parametrize("extra, match", [
    (["--set", "nside=100"], "nside"), (["--set", "instrument.fraction=1.5"], "fraction"),
    (["--set", "bands.bands=[90]"], "bands.bands"), (["--set", "noise.detector_nep=-1.0"],
                                                     "noise.detector_nep"),
    (["--set", "bands.nsub=3", "--set", "bands.nrec=2"], "bands.nsub"),
    (["--set", "pointing.strategy='spiral'"], "pointing.strategy"),
    (["/nonexistent/config.toml"], "not found")])
def test_simulate_bad_input(tmp_path, capsys, extra, match):
    assert main(["simulate", "--out", str(tmp_path / "x")] + extra) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_run_then_spectra(tmp_path, capsys):
    out = tmp_path / "run"
    small = SMALL + ["--set", "mapmaking.tol=1e-5", "--set", "bands.bands=[150]"]
    assert main(["run", "--out", str(out)] + small) == 0
    rec = out / "reconstruction"
    for name in ("maps.fits", "residuals.fits", "seenpix.fits", "metadata.json",
                 "convergence.json", "maps.png", "convergence.png"):
        assert (rec / name).stat().st_size > 0
    assert main(["spectra", "--out", str(out), "--aposize", "0"]) == 0
    with np.load(out / "spectra" / "spectra.npz") as f:
        assert f["Dl_BB"].shape[:2] == (1, 1) and f["Nl_BB"].shape == f["Dl_BB"].shape
        assert np.all(np.isfinite(f["Dl_BB"]))
    assert (out / "spectra" / "spectra_bb.png").stat().st_size > 0
    # the [analysis] binning is honoured (it was always Δℓ = 30 from ℓ_eff 40)
    assert main(["spectra", "--out", str(out), "--aposize", "0", "--force",
                 "--set", "analysis.nlb=10", "--set", "analysis.lmin=15.0"]) == 0
    with np.load(out / "spectra" / "spectra.npz") as f:
        ell = f["ell_eff"]
    assert np.allclose(np.diff(ell), 10) and 15 <= ell[0] < 25
    assert main(["spectra", "--out", str(tmp_path / "nothing")]) == 2
    assert "run qubic-cl reconstruct first" in capsys.readouterr().err


def test_monte_carlo_dry_run_plans_and_writes_nothing(tmp_path, capsys):
    """noise / forecast --dry-run: the realisations done and to do per nrec, the batch,
    the memory and H, Hᵀ timed on this device; no folder is created."""
    out = tmp_path / "mc"
    assert main(["noise", "--small", "--nrec", "1", "2", "--out", str(out), "--dry-run",
                 "--set", "mapmaking.batch=4"]) == 0
    text = capsys.readouterr().out
    assert "H and Hᵀ timed now on" in text and "nothing written (--dry-run)" in text
    for nrec in (1, 2):
        assert (f"nrec {nrec}: 16 noise realisations, 0 already in "
                f"{out / 'forecast' / f'noise_nrec{nrec}'}, 16 to compute, 4 solved together"
                in text)
    assert not out.exists()
    assert main(["fit", "--small", "--case", "4", "--out", str(out), "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "nrec 2: 16 noise realisations" in text and "nrec 1:" not in text
    assert not out.exists()
    # what the run would refuse before any work, the dry-run refuses too
    assert main(["fit", "--small", "--case", "4", "--out", str(out), "--dry-run", "--set",
                 'analysis.covariance="mc"']) == 2
    assert "rank ≤ 15, never positive definite" in capsys.readouterr().err
    assert not out.exists()


def test_forecast_dry_run_reports_the_interrupted_stages(tmp_path, capsys):
    """fit --dry-run in a folder left by killed runs: a batch's and the sky
    reconstruction's PCG checkpoints with their iterations (and the batch's PCG time),
    the time left at the cost the newest realisation file records, and the spectra partly
    done (this binning's key), read from the files; a run holding the folder is named
    first; nothing changes in the folder."""
    import numpy as np

    from qubic_cl.workflows.cases import CASES, small_config
    from qubic_cl.workflows.forecast_files import binning_key
    f = tmp_path / "mc" / "forecast"
    (f / "noise_nrec1").mkdir(parents=True)
    (f / "case1").mkdir()
    np.savez(f / "noise_nrec1" / ".pcg_batch_0000_0003.npz", iteration=np.array(14),
             h_time=np.array([100.0, 300.0, 200.0, 290.0]))
    # a realisation done by a version that records its cost (16 s in a batch of 4)
    np.savez(f / "noise_nrec1" / "noise_0015.npz", seconds=np.array(16.0),
             batch=np.array(4))
    np.savez(f / ".pcg_sky_cmb_nrec1.npz", iteration=np.array(120))
    key = binning_key(small_config(), CASES[1], [])
    np.savez(f / "case1" / ".spectra_partial.npz", key=np.array(key), k=np.arange(5),
             signal=np.zeros((5, 3, 4)), noise=np.zeros((5, 3, 4)))
    # the run still at work in the folder (this process stands for it)
    (f / ".qubic_cl.lock").write_text(json.dumps(
        {"pid": os.getpid(), "host": socket.gethostname(), "since": "2026-12-20 07:05:39",
         "command": "qubic-cl forecast"}))
    before = sorted(p.name for p in f.rglob("*"))
    assert main(["fit", "--small", "--case", "1", "--out", str(tmp_path / "mc"),
                 "--dry-run", "--set", "mapmaking.batch=4"]) == 0
    text = capsys.readouterr().out
    assert (f"note: a run holds {f} now (qubic-cl forecast, process {os.getpid()}, since "
            "2026-12-20 07:05:39)") in text
    assert (".pcg_batch_0000_0003.npz: PCG checkpoint at iteration 14 after 5 min of PCG"
            in text)
    assert ("noise_0015.npz, the newest here, records 16.0 s per realisation (a batch of 4):"
            " about 4 min for the 15 to compute at that rate") in text
    assert ("case 1: sky reconstruction sky_cmb_nrec1.npz: to finish, PCG checkpoint at "
            "iteration 120") in text
    assert "case 1: spectra: 5 of 16 realisations done, 11 to compute" in text
    assert sorted(p.name for p in f.rglob("*")) == before
    # another binning: the partial spectra do not count
    (f / ".qubic_cl.lock").unlink()                          # the run has ended
    assert main(["fit", "--small", "--case", "1", "--out", str(tmp_path / "mc"),
                 "--dry-run", "--set", "analysis.nlb=10"]) == 0
    text = capsys.readouterr().out
    assert "case 1: spectra of 16 realisations: to compute" in text
    assert "note: a run holds" not in text
