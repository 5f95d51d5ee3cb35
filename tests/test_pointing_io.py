"""HDF5 pointing files: exact round trip, layout, atomic writes, errors."""
import os

import h5py
import numpy as np
import pytest

from qubic_cl.pointing import Pointing
from qubic_cl.pointing_io import FORMAT_VERSION, load_pointing, save_pointing
from qubic_cl.scanning import repeat_pointing, sweeping_pointing

FIELDS = ("azimuth", "elevation", "pitch", "angle_hwp", "time")


def assert_same(a, b):
    for name in FIELDS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.date_obs, a.latitude, a.longitude, a.period, a.fix_az) == \
        (b.date_obs, b.latitude, b.longitude, b.period, b.fix_az)
    assert np.array_equal(a.galactic_to_instrument(), b.galactic_to_instrument())


@pytest.mark.parametrize("make", [
    lambda: Pointing.random(50, seed=3, date_obs="2019-06-21 03:04:05", period=0.3,
                            latitude=-75.1, longitude=123.3),
    lambda: repeat_pointing(60, nhwp_angles=3),            # tiled, non-monotonic time
    lambda: sweeping_pointing(duration=0.05),
    lambda: sweeping_pointing(duration=0.05, fix_azimuth=dict(
        apply=True, az=50, el=50, el_step=1, fix_hwp=True, fix_pitch=False))],
    ids=["random", "repeat", "sweeping", "fixed-azimuth"])
def test_round_trip_exact(tmp_path, make):
    p = make()
    path = save_pointing(tmp_path / "p.h5", p)
    assert_same(p, load_pointing(path))


def test_round_trip_rotations(tmp_path):
    src = Pointing.random(20, seed=4)
    p = Pointing.from_rotations(src.galactic_to_instrument(), src.angle_hwp, period=2.0)
    q = load_pointing(save_pointing(tmp_path / "r.h5", p))
    assert q.rotations is not None
    assert_same(p, q)


def test_layout(tmp_path):
    p = repeat_pointing(30, nhwp_angles=3)
    save_pointing(tmp_path / "p.h5", p)
    with h5py.File(tmp_path / "p.h5", "r") as f:
        assert set(f) == set(FIELDS)                       # no rotations for az/el pointings
        for name in FIELDS:
            assert f[name].dtype == np.float64 and f[name].shape == (30,)
        assert f["time"].attrs["units"] == "s" and f["azimuth"].attrs["units"] == "deg"
        assert f.attrs["date_obs"] == p.date_obs and f.attrs["format_version"] == FORMAT_VERSION
        assert f.attrs["latitude"] == p.latitude and f.attrs["period"] == 1.0
        assert not f.attrs["fix_az"]


def test_atomic_write_failure_keeps_old_file(tmp_path):
    good = Pointing.random(10, seed=1)
    path = save_pointing(tmp_path / "p.h5", good)
    bad = Pointing.random(10, seed=2)
    bad.time = np.array(["not a time"] * 10)         # fails mid-write, after the angles
    with pytest.raises(ValueError):
        save_pointing(path, bad)
    assert os.listdir(tmp_path) == ["p.h5"]          # no temporary file left over
    assert_same(good, load_pointing(path))


def test_save_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing_dir"):
        save_pointing(tmp_path / "missing_dir" / "p.h5", Pointing.random(3))
    with pytest.raises(ValueError, match="pointing"):
        save_pointing(tmp_path / "p.h5", {"azimuth": [0.0]})
    assert os.listdir(tmp_path) == []


def test_load_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.h5"):
        load_pointing(tmp_path / "nothere.h5")


def _saved(tmp_path):
    path = save_pointing(tmp_path / "p.h5", Pointing.random(8, seed=1))
    return path


def test_load_missing_dataset(tmp_path):
    path = _saved(tmp_path)
    with h5py.File(path, "a") as f:
        del f["pitch"]
    with pytest.raises(ValueError, match=r"p\.h5.*missing dataset 'pitch'"):
        load_pointing(path)


def test_load_missing_attribute(tmp_path):
    path = _saved(tmp_path)
    with h5py.File(path, "a") as f:
        del f.attrs["date_obs"]
    with pytest.raises(ValueError, match=r"p\.h5.*missing attribute 'date_obs'"):
        load_pointing(path)


def test_load_inconsistent_or_foreign(tmp_path):
    path = _saved(tmp_path)
    with h5py.File(path, "a") as f:
        del f["elevation"]
        f["elevation"] = np.zeros(5)
    with pytest.raises(ValueError, match=r"p\.h5.*elevation"):
        load_pointing(path)
    path = _saved(tmp_path)
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(ValueError, match="format_version"):
        load_pointing(path)
    text = tmp_path / "text.h5"
    text.write_text("azimuth elevation\n")
    with pytest.raises(ValueError, match="text.h5"):
        load_pointing(text)

