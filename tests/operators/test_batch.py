"""The batched operator: H, Hᵀ and N⁻¹ on k right-hand sides in one kernel pass.

Every column of a batched result must be the single-RHS result for that column, bit for
bit (same per-column arithmetic and summation order in the kernels), in float32 and
float64. Real kernels on the default OpenCL device (PoCL on CI), small sizes."""
import numpy as np
import pytest

from qubic_cl.instrument.bands import sub_bands
from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.operators.acquisition import Acquisition, polychromatic_acquisition
from qubic_cl.operators.invn import InvN
from qubic_cl.pointing import Pointing

ADJ_TOL = {np.dtype(np.float32): 1e-5, np.dtype(np.float64): 1e-12}
NSIDE = 16
NSAMP = 37                    # padded to 128 (float32) / 64 (float64) samples on the device

# nmap 1 (one map, 4 sub-frequencies), nmap 2 (two groups), nmap 4 (one map per ν_j)
LAYOUTS = {"nmap1": dict(nrec=1, per_sub=False), "nmap2": dict(nrec=2, per_sub=False),
           "nmap4": dict(nrec=1, per_sub=True)}


@pytest.fixture(scope="module")
def setup():
    return Pointing.random(NSAMP, seed=3), QubicInstrument(150, detectors=slice(0, 992, 45))


_CACHE = {}


def acquisition(setup, dtype, layout="nmap2", transpose="deterministic"):
    key = (np.dtype(dtype), layout, transpose)
    if key not in _CACHE:
        pointing, inst = setup
        kw = LAYOUTS[layout]
        _CACHE[key] = polychromatic_acquisition(
            inst, pointing, NSIDE, sub_bands(150, 4, kw["nrec"]),
            per_subfrequency_maps=kw["per_sub"], dtype=dtype, transpose=transpose)
    return _CACHE[key]


def invn(H):
    rng = np.random.default_rng(9)
    return InvN(rng.uniform(0.5, 2.0, H.ndet), H.nsamp, 1.0, fknee=0.2, ncorr=5,
                nsamp_pad=H.nsamp_pad, dtype=H.dtype, device=H.device)


def columns(H, k, rng):
    return rng.normal(size=(k,) + H.shapein), rng.normal(size=(k,) + H.shapeout)


# --- equal to k single-RHS applications -------------------------------------------
@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_forward_batch_bit_identical(setup, dtype, layout, rng):
    H = acquisition(setup, dtype, layout)
    k = 3
    X, _ = columns(H, k, rng)
    assert H.nmap == {"nmap1": 1, "nmap2": 2, "nmap4": 4}[layout]
    assert X.shape == ((k, 3, H.npix) if H.nmap == 1 else (k, H.nmap, 3, H.npix))
    maps = H.maps_to_device_batch(X)
    assert maps.shape == (H.nmap, H.npix, k, 4)
    got = H.forward_device_batch(maps, k).get()
    assert got.shape == (k, H.ndet, H.nsamp_pad) and got.dtype == dtype
    for c in range(k):          # the whole padded device TOD, padding included
        assert np.array_equal(got[c], H.forward_device(H.maps_to_device(X[c])).get())
    host = H.apply_batch(X)
    assert host.shape == (k,) + H.shapeout
    assert np.array_equal(host, np.stack([H(x) for x in X]))


@pytest.mark.parametrize("layout,k", [(name, 4) for name in LAYOUTS] + [("nmap2", 11),
                                                                        ("nmap2", 19)])
def test_transpose_batch_bit_identical(setup, dtype, layout, k, rng):
    """k = 4: the kernel's scalar column loop; 11: one 8-column vector and 3 scalar; 19:
    two groups of QCL_KT = 16 columns (the geometry evaluated twice)."""
    H = acquisition(setup, dtype, layout)
    _, Y = columns(H, k, rng)
    tod = H.tod_to_device_batch(Y)
    window = H.transpose_device_batch(tod, k).get()
    assert window.shape == (H.nmap, H.npix_acc, k, 4) and window.dtype == H.acc_dtype
    assert H.batch_columns_per_pass(k) == k
    for c in range(k):
        single = H.transpose_device(H.tod_to_device(Y[c])).get()
        assert np.array_equal(window[:, :, c], single)
    host = H.apply_transpose_batch(Y)
    assert host.shape == (k,) + H.shapein
    assert np.array_equal(host, np.stack([H.T(y) for y in Y]))


@pytest.mark.parametrize("per_pass", [1, 3])
def test_transpose_batch_in_passes(setup, dtype, per_pass, rng):
    """Partials too large for one allocation: the columns go in passes of kc columns
    (reduce_partials_batch), with the same bits."""
    H = acquisition(setup, dtype)
    k = 4
    _, Y = columns(H, k, rng)
    tod = H.tod_to_device_batch(Y)
    full = H.transpose_device_batch(tod, k).get()
    per_col = H.npartials() * H.nmap * H.npix_acc * H.partial_width() * H.acc_dtype.itemsize
    limit = per_pass * per_col
    assert H.batch_columns_per_pass(k, limit) == per_pass
    assert np.array_equal(H.transpose_device_batch(tod, k, max_partial_bytes=limit).get(), full)


def test_transpose_batch_deterministic(setup, dtype, rng):
    H = acquisition(setup, dtype, "nmap4")
    k = 5
    _, Y = columns(H, k, rng)
    tod = H.tod_to_device_batch(Y)
    first = H.transpose_device_batch(tod, k).get()
    for _ in range(2):
        assert np.array_equal(H.transpose_device_batch(tod, k).get(), first)


def test_transpose_batch_atomic(setup, dtype, rng):
    """The atomic batched Hᵀ agrees with the deterministic one to accumulator rounding."""
    H = acquisition(setup, dtype, "nmap2", "atomic")
    Hd = acquisition(setup, dtype, "nmap2")
    k = 3
    _, Y = columns(H, k, rng)
    got = H.apply_transpose_batch(Y)
    ref = Hd.apply_transpose_batch(Y)
    tol = 1e-6 if dtype == np.float32 else 1e-12
    for c in range(k):
        assert np.allclose(got[c], ref[c], rtol=0, atol=tol * np.abs(ref[c]).max())
    X, _ = columns(H, k, rng)
    assert np.array_equal(H.apply_batch(X), Hd.apply_batch(X))    # one forward kernel


def test_invn_batch_bit_identical(setup, dtype, rng):
    H = acquisition(setup, dtype)
    N = invn(H)
    k = 3
    dev = H.device
    x = rng.normal(size=(k, H.ndet, H.nsamp_pad))     # padding filled: must be ignored
    got = N.apply_device_batch(dev.to_device(x, dtype), k).get()
    assert got.shape == x.shape and got.dtype == dtype
    assert np.all(got[..., H.nsamp:] == 0)
    for c in range(k):
        assert np.array_equal(got[c], N.apply_device(dev.to_device(x[c], dtype)).get())
    clean = x.copy()
    clean[..., H.nsamp:] = 0
    assert np.array_equal(N.apply_device_batch(dev.to_device(clean, dtype), k).get(), got)


def test_chain_bit_identical(setup, dtype, rng):
    """Hᵀ N⁻¹ H on k columns: the forward's padding samples (non-zero on the device) are
    zeroed by N⁻¹ and contribute nothing to Hᵀ."""
    H = acquisition(setup, dtype, "nmap4")
    N = invn(H)
    k = 3
    X, _ = columns(H, k, rng)
    tod = H.forward_device_batch(H.maps_to_device_batch(X), k)
    assert H.nsamp_pad == H.nsamp or np.any(tod.get()[..., H.nsamp:] != 0)
    ntod = N.apply_device_batch(tod, k)
    out = H.window_to_maps_batch(H.transpose_device_batch(ntod, k).get(), k)
    for c in range(k):
        t = H.forward_device(H.maps_to_device(X[c]))
        single = H.window_to_maps(H.transpose_device(N.apply_device(t)).get())
        assert np.array_equal(out[c], single)


# --- operator properties --------------------------------------------------------------
@pytest.mark.parametrize("layout", ["nmap1", "nmap4"])
def test_adjoint_per_column(setup, dtype, layout, rng):
    H = acquisition(setup, dtype, layout)
    k = 4
    X, Y = columns(H, k, rng)
    hx = H.apply_batch(X).astype(float)
    hty = H.apply_transpose_batch(Y).astype(float)
    for c in range(k):
        lhs, rhs = np.vdot(hx[c], Y[c]), np.vdot(X[c], hty[c])
        assert abs(lhs - rhs) / (np.linalg.norm(hx[c]) * np.linalg.norm(Y[c])) < ADJ_TOL[dtype]


def test_k1_equals_single(setup, dtype, rng):
    H = acquisition(setup, dtype, "nmap2")
    X, Y = columns(H, 1, rng)
    assert np.array_equal(H.apply_batch(X)[0], H(X[0]))
    assert np.array_equal(H.apply_transpose_batch(Y)[0], H.T(Y[0]))
    w1 = H.transpose_device_batch(H.tod_to_device_batch(Y), 1).get()
    assert np.array_equal(w1[:, :, 0], H.transpose_device(H.tod_to_device(Y[0])).get())


def test_columns_independent(setup, rng):
    """A column's result does not depend on the other columns (here: zero columns)."""
    H = acquisition(setup, np.float64, "nmap2")
    X, Y = columns(H, 3, rng)
    X[1] = 0
    Y[0] = 0
    hx, hty = H.apply_batch(X), H.apply_transpose_batch(Y)
    assert np.all(hx[1] == 0) and np.all(hty[0] == 0)
    assert np.array_equal(hx[2], H(X[2])) and np.array_equal(hty[2], H.T(Y[2]))


def test_padding_and_window(setup, dtype, rng):
    H = acquisition(setup, dtype, "nmap2")
    k = 2
    _, Y = columns(H, k, rng)
    tod = H.tod_to_device_batch(Y).get()
    # the padding follows the device's vector width (none on the GPU path)
    assert tod.shape == (k, H.ndet, H.nsamp_pad) and H.nsamp_pad % H.samples_per_item == 0
    assert np.all(tod[..., H.nsamp:] == 0)
    assert np.array_equal(tod[..., :H.nsamp], Y.astype(dtype))
    window = np.ones((H.nmap, H.npix_acc, k, 4))
    maps = H.window_to_maps_batch(window, k)
    assert maps.shape == (k, H.nmap, 3, H.npix)
    inside = np.zeros(H.npix, bool)
    inside[H.pix0:H.pix0 + H.npix_acc] = True
    assert np.all(maps[..., inside] == 1) and np.all(maps[..., ~inside] == 0)


def test_monochromatic_nmap1_shapes(setup, rng):
    pointing, inst = setup
    H = Acquisition(inst, pointing, NSIDE, [150e9], [37.5e9], dtype=np.float64)
    X, Y = columns(H, 2, rng)
    assert X.shape == (2, 3, H.npix)
    assert H.window_to_maps_batch(
        H.transpose_device_batch(H.tod_to_device_batch(Y), 2).get(), 2).shape == X.shape
    assert np.array_equal(H.apply_batch(X), np.stack([H(x) for x in X]))


@pytest.mark.slow
def test_larger_batch_bit_identical(rng):
    """nside 64, 256 samples, 8 sub-frequency maps, k = 8: many work-items per partial."""
    pointing = Pointing.random(256, seed=5)
    inst = QubicInstrument(150, detectors=slice(0, 992, 8))
    for dt in (np.float32, np.float64):
        H = polychromatic_acquisition(inst, pointing, 64, sub_bands(150, 8),
                                      per_subfrequency_maps=True, dtype=dt)
        N = invn(H)
        k = 8
        X, Y = columns(H, k, rng)
        tod = H.forward_device_batch(H.maps_to_device_batch(X), k)
        back = H.transpose_device_batch(N.apply_device_batch(tod, k), k).get()
        hty = H.apply_transpose_batch(Y)
        for c in (0, 5, 7):
            t = H.forward_device(H.maps_to_device(X[c]))
            assert np.array_equal(tod.get()[c], t.get())
            assert np.array_equal(back[:, :, c], H.transpose_device(N.apply_device(t)).get())
            assert np.array_equal(hty[c], H.T(Y[c]))


# --- bad input ------------------------------------------------------------------------
def test_bad_inputs(setup, rng):
    H = acquisition(setup, np.float32, "nmap2")
    N = invn(H)
    dev = H.device
    X, Y = columns(H, 2, rng)
    maps = H.maps_to_device_batch(X)
    tod = H.tod_to_device_batch(Y)
    for k in (0, -1, 1.5, True, "2", None):
        with pytest.raises(ValueError, match="^k:"):
            H.forward_device_batch(maps, k)
        with pytest.raises(ValueError, match="^k:"):
            H.transpose_device_batch(tod, k)
        with pytest.raises(ValueError, match="^k:"):
            N.apply_device_batch(tod, k)
        with pytest.raises(ValueError, match="^k:"):
            H.window_to_maps_batch(np.zeros((H.nmap, H.npix_acc, 2, 4)), k)
    with pytest.raises(ValueError, match="^maps_dev:"):
        H.forward_device_batch(maps, 3)                       # k does not match the maps
    with pytest.raises(ValueError, match="^maps_dev:"):
        H.forward_device_batch(H.maps_to_device(X[0]), 1)     # single-RHS layout
    with pytest.raises(ValueError, match="^tod_dev:"):
        H.forward_device_batch(maps, 2, tod_dev=dev.empty((2, H.ndet, H.nsamp_pad + 1),
                                                          np.float32))
    with pytest.raises(ValueError, match="^tod_dev:"):
        H.transpose_device_batch(tod, 1)
    with pytest.raises(ValueError, match="^tod_dev:"):
        H.transpose_device_batch(dev.to_device(tod.get(), np.float64), 2)
    with pytest.raises(ValueError, match="^x:"):
        H.maps_to_device_batch(X[0])                          # no batch axis
    with pytest.raises(ValueError, match="^x:"):
        H.apply_batch(np.zeros((0,) + H.shapein))
    with pytest.raises(ValueError, match="^x:"):
        H.apply_batch(np.zeros((2, 3, H.npix)))               # nmap 2 expects (k, 2, 3, npix)
    bad = X.copy()
    bad[1, 0, 2, 5] = np.nan
    with pytest.raises(ValueError, match="^x: contains NaN"):
        H.apply_batch(bad)
    with pytest.raises(ValueError, match="^y:"):
        H.tod_to_device_batch(Y[0])
    with pytest.raises(ValueError, match="^y:"):
        H.apply_transpose_batch(np.zeros((2, H.ndet, H.nsamp + 1)))
    with pytest.raises(ValueError, match="^window:"):
        H.window_to_maps_batch(np.zeros((H.nmap, H.npix_acc, 3, 4)), 2)
    with pytest.raises(ValueError, match="^tod_dev:"):
        N.apply_device_batch(tod, 3)
    with pytest.raises(ValueError, match="^out:"):
        N.apply_device_batch(tod, 2, out=dev.empty((2, H.ndet, H.nsamp_pad), np.float64))
    with pytest.raises(ValueError, match="^out:"):
        N.apply_device_batch(tod, 2, out=tod)
