"""``qubic-cl cmm`` end to end on the tiny configuration: simulate, then component
map-making; its files, the resume of an interrupted fit, --dry-run, and the refusals of
bad inputs (one line naming the key, exit status 2, nothing changed on disk)."""
import json
import shutil

import healpy as hp
import numpy as np
import pytest
from cli_world import SMALL, snapshot

from qubic_cl import cmm, config, provenance
from qubic_cl.cli import main
from qubic_cl.config import SimulationConfig
from qubic_cl.workflows.cmm import make_cmm
from qubic_cl.workflows.cmm_files import load_cmm

pytestmark = pytest.mark.slow

#: the tiny configuration at nside 16 with 200 pointings: at nside 32 with 60 the
#: component system has more unknowns than samples (refused, below); a PCG tolerance of
#: 1e-6 and a β tolerance of 0.01 keep the fit to seconds
TINY = SMALL + ["--set", "nside=16", "--set", "pointing.npointings=200"]
CMM = TINY + ["--set", "cmm.tol=1e-6", "--set", "cmm.beta_tol=0.01"]
SETS = [v for k, v in zip(CMM, CMM[1:]) if k == "--set"]
JSON_KEYS = {"beta_d", "converged", "outer_iterations", "pcg_iterations", "chi2_per_sample",
             "history", "seconds", "configuration", "product", "beta_d_true",
             "residual_rms_patch", "mixing", "components", "resumed_steps"}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The tiny simulation (with its noise) and its component map-making."""
    root = tmp_path_factory.mktemp("cmm")
    assert main(["simulate", "--out", str(root / "sim")] + CMM) == 0
    shutil.copytree(root / "sim", root / "bare")           # without cmm/
    assert main(["cmm", "--out", str(root / "sim")] + CMM) == 0
    return root


def test_cmm_writes_its_files(world, capsys):
    folder = world / "sim" / "cmm"
    names = {p.name for p in folder.iterdir()}
    assert names == {"components.fits", "beta.fits", "cmm.json", "components.png",
                     "beta_history.png"}                    # no outer_steps/, no debris
    maps = np.array(hp.read_map(folder / "components.fits", field=None))
    assert maps.shape == (6, 12 * 16 ** 2) and np.all(np.isfinite(maps))
    d = load_cmm(folder)
    assert d.names == ("cmb", "dust") and d.components.shape == (2, 3, 12 * 16 ** 2)
    meta = json.loads((folder / "cmm.json").read_text())
    assert JSON_KEYS <= set(meta)
    assert isinstance(d.beta_d, float) and d.beta_d == meta["beta_d"]
    lo, hi = cmm.BETA_RANGE
    assert lo < d.beta_d < hi and meta["beta_d_true"] == 1.54
    assert meta["outer_iterations"] == len(meta["history"]) == len(meta["pcg_iterations"]) >= 3
    assert meta["chi2_per_sample"] == min(h["chi2_per_sample"] for h in meta["history"])
    assert meta["configuration"]["cmm"]["beta_tol"] == 0.01
    # every file carries the record of one cmm product made from this simulation
    sim = provenance.read_product(world / "sim" / "tod.h5")
    records = [provenance.read_product(folder / n)
               for n in ("components.fits", "beta.fits", "cmm.json")]
    assert {r["id"] for r in records} == {d.product["id"]}
    assert records[0]["kind"] == "cmm" and records[0]["inputs"] == {"simulation": sim["id"]}
    # a second run refuses to overwrite it, naming --force
    before = snapshot(world / "sim")
    assert main(["cmm", "--out", str(world / "sim")] + CMM) == 2
    assert "--force" in capsys.readouterr().err
    assert snapshot(world / "sim") == before


def test_an_interrupted_fit_resumes_to_the_same_result(world, tmp_path, capsys):
    """Interrupted after its third outer step, the fit keeps the three; the same command
    then solves only the others, and its result is the uninterrupted one bit for bit."""
    out = tmp_path / "sim"
    shutil.copytree(world / "bare", out)
    cfg = SimulationConfig.load(None, SETS, output=str(out))
    lines = []

    def log(line):
        lines.append(line)
        if sum("outer step" in x for x in lines) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        make_cmm(cfg, log=log)
    folder = out / "cmm"
    assert sorted(p.name for p in (folder / "outer_steps").iterdir()) == [
        "step_000.npz", "step_001.npz", "step_002.npz"]
    assert not (folder / "cmm.json").exists() and not (folder / ".qubic_cl.lock").exists()
    capsys.readouterr()
    loud = [a for a in CMM if a != "--quiet"]                # a line per outer step
    assert main(["cmm", "--out", str(out)] + loud) == 0
    text = capsys.readouterr().out
    assert "resuming the fit after its 3 outer step(s)" in text
    assert text.count("(done earlier)") == 3 and "(3 done earlier)" in text
    assert not (folder / "outer_steps").exists()
    mine, theirs = load_cmm(folder), load_cmm(world / "sim" / "cmm")
    np.testing.assert_array_equal(mine.components, theirs.components)
    assert mine.beta_d == theirs.beta_d and mine.product == theirs.product
    keep = ("beta_d", "chi2_per_sample", "niter")
    assert ([{k: h[k] for k in keep} for h in mine.metadata["history"]]
            == [{k: h[k] for k in keep} for h in theirs.metadata["history"]])
    assert mine.metadata["resumed_steps"] == 3


def test_noiseless_data_give_the_sky_beta(tmp_path, capsys):
    """Without noise the data are the model's at the sky's β_d = 1.54 (the same sub-bands,
    one MBB, no beam; the Planck-like maps outside the patch without their noise), so the
    profile's minimum is the sky's β_d: from 1.40 the fit stops within its tolerance of it
    (1e-3 here; the test asks 0.01)."""
    out = tmp_path / "sim"
    sets = TINY + [
        "--set", "noise.enabled=false", "--set", 'precision="float64"',
        "--set", "mapmaking.planck_noise=false",
        "--set", "cmm.beta_start=1.4", "--set", "cmm.tol=1e-8"]
    assert main(["simulate", "--out", str(out)] + sets) == 0
    assert main(["cmm", "--out", str(out)] + sets) == 0
    d = load_cmm(out / "cmm")
    assert d.metadata["converged"] and abs(d.beta_d - 1.54) < 0.01
    rms = d.metadata["residual_rms_patch"]
    assert max(rms["cmb"]) < 0.05 and max(rms["dust"]) < 0.5      # µK_CMB on the patch
    assert "β_d = 1.5" in capsys.readouterr().out


def test_dry_run_checks_and_writes_nothing(world, capsys):
    before = snapshot(world / "bare")
    assert main(["cmm", "--out", str(world / "bare"), "--dry-run"] + CMM) == 0
    text = capsys.readouterr().out
    assert "components cmb, dust (one β_d over the patch)" in text and "unknowns" in text
    assert "nothing written (--dry-run)" in text
    assert snapshot(world / "bare") == before and not (world / "bare" / "cmm").exists()
    # what the run refuses, the dry-run refuses: the finished product without --force
    assert main(["cmm", "--out", str(world / "sim"), "--dry-run"] + CMM) == 2
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("sets, match", [
    (["cmm.beta_start=5.0"], "cmm.beta_start: must be a number in [0.5, 3]"),
    (['cmm.components=["foo"]'], "cmm.components"),
    (["cmm.nside_beta=32"], "cmm.nside_beta: must be 0 or a power of 2 <= nside = 16"),
    (["cmm.nside_beta=3"], "cmm.nside_beta: must be 0 or a power of 2"),
    (['cmm.components=["cmb"]'], "cmm.components: the sky has dust"),
    (['cmm.components=["dust"]'], "cmm.components: the sky has cmb"),
    (['cmm.mixing="free"'], "cmm.mixing"),
    (["sky.synchrotron=true"], "sky.synchrotron"),
    (["sky.dust=false"], "sky.dust"),
    (["sky.beta_d=1.6"], "sky.beta_d = 1.6 here, 1.54"),          # not the simulation's
    (["instrument.ndet=16"], "instrument.ndet = 16 here, 40"),
], ids=["beta-start", "unknown-component", "nside-beta-above-nside", "nside-beta-not-pow2",
        "no-dust-component", "no-cmb-component", "mixing", "synchrotron", "no-dust",
        "other-sky", "other-ndet"])
def test_bad_inputs_are_refused_before_any_work(world, capsys, sets, match):
    before = snapshot(world / "bare")
    argv = ["cmm", "--out", str(world / "bare")] + CMM
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and match in err, err
    assert snapshot(world / "bare") == before and not (world / "bare" / "cmm").exists()


def test_an_undetermined_system_is_refused(tmp_path, capsys):
    """The tiny configuration as it is (nside 32, 60 pointings): 6 x 1000-odd unknowns for
    4800 samples, every β_d fits; refused before the folder is made."""
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out)] + SMALL) == 0
    before = snapshot(out)
    assert main(["cmm", "--out", str(out)] + SMALL) == 2
    err = capsys.readouterr().err
    assert "unknowns" in err and "β_d is not determined" in err and err.count("\n") == 1
    assert main(["cmm", "--out", str(out), "--dry-run"] + SMALL) == 2     # the dry-run too
    assert "β_d is not determined" in capsys.readouterr().err
    assert snapshot(out) == before and not (out / "cmm").exists()


def test_a_cmm_of_another_simulation_is_refused(world, tmp_path, capsys):
    other = tmp_path / "other"
    sets = CMM + ["--set", "sky.seed_cmb=9"]
    assert main(["simulate", "--out", str(other)] + sets) == 0
    shutil.copytree(world / "sim" / "cmm", other / "cmm")
    before = snapshot(other)
    assert main(["cmm", "--out", str(other)] + sets) == 2
    err = capsys.readouterr().err
    assert "was made from another simulation" in err and str(other / "tod.h5") in err
    assert snapshot(other) == before


def test_the_table_uses_the_range_of_the_library():
    """cmm.beta_start's bounds are the solver's physical range, both ends."""
    b = config.BOUNDS["cmm.beta_start"]
    assert (b.lo, b.hi) == cmm.BETA_RANGE
    assert set(SimulationConfig().cmm.components) <= set(cmm.COMPONENTS)


def test_the_beta_file_holds_one_value_or_a_map(tmp_path):
    """beta.fits: one β_d as a one-row table, a map as a HEALPix map with UNSEEN where
    unconstrained; read back as a float or a map with NaN there."""
    from qubic_cl.workflows.cmm_files import read_beta, write_beta
    product = {"kind": "cmm", "id": "0" * 16}
    write_beta(tmp_path / "one.fits", 1.5432, product)
    assert read_beta(tmp_path / "one.fits") == 1.5432
    beta = np.full(12 * 2 ** 2, 1.6)
    beta[:5] = np.nan
    write_beta(tmp_path / "map.fits", beta, product)
    back = read_beta(tmp_path / "map.fits")
    np.testing.assert_array_equal(np.isnan(back), np.isnan(beta))
    np.testing.assert_array_equal(back[5:], beta[5:])
    for name in ("one.fits", "map.fits"):
        assert provenance.read_product(tmp_path / name) == product


@pytest.mark.parametrize("mode", ["beta-map", "blind"])
def test_beta_map_and_blind_fits_write_their_files(world, tmp_path, capsys, mode):
    """``cmm.nside_beta = 2`` (a β_d map) and ``cmm.mixing = "blind"`` on the tiny
    simulation: the same files; β_d a map (null where no unknown lies) or absent (the
    fitted W in ``mixing``)."""
    folder = tmp_path / "sim"
    shutil.copytree(world / "bare", folder)
    sets = ["cmm.nside_beta=2"] if mode == "beta-map" else ['cmm.mixing="blind"']
    argv = ["cmm", "--out", str(folder)] + CMM
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 0
    out = capsys.readouterr().out
    meta = json.loads((folder / "cmm" / "cmm.json").read_text())
    assert meta["outer_iterations"] == len(meta["history"]) >= 2
    d = load_cmm(folder / "cmm")
    assert d.components.shape == (2, 3, 12 * 16 ** 2) and np.all(np.isfinite(d.components))
    lo, hi = cmm.BETA_RANGE
    if mode == "beta-map":
        beta = np.array([np.nan if b is None else b for b in meta["beta_d"]])
        assert beta.shape == (48,) and np.isfinite(beta).sum() >= 1
        assert np.all((beta[np.isfinite(beta)] >= lo) & (beta[np.isfinite(beta)] <= hi))
        np.testing.assert_array_equal(d.beta_d, beta)         # beta.fits: the same map
        assert meta["mixing"] is None
    else:
        assert meta["beta_d"] is None and d.beta_d is None
        for band in ("150", "220"):
            W = np.array(meta["mixing"][band])
            assert W.shape == (2, 2) and np.all(W[:, 0] == 1) and np.all(W[:, 1] > 0)
    assert "outer steps" in out, out
