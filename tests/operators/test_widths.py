"""The kernels give the same results at every vector width, and on the GPU path.

Every operation of the kernels acts lane by lane, so a sample's value does not depend on
the width: the TOD of H (single, batched, mixing build), the preconditioner blocks and
N⁻¹ are bit-identical at widths 1, 4, 8 and 16 and on the GPU path (one sample per
work-item, work-groups of the device's size; selected on PoCL here by
``Device(gpu_path=True)``, as ``QUBIC_CL_KERNEL_PATH=gpu`` does). The deterministic Hᵀ
adds each pixel's terms, the same bits at every width, in the order of its work-items
(detector, width × 8 samples) and of their split into partial maps, both of which follow
the width: its float64 sums then differ at rounding level (≤ 1e-15 of the map's largest
value), and each width stays bit-reproducible run to run."""
import numpy as np
import pytest

from qubic_cl.device import TARGET_NAMES, WIDTH_ENV, Device, WidthError, get_device
from qubic_cl.instrument.bands import sub_bands
from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.mapmaking.blocks import block_diagonal
from qubic_cl.operators.acquisition import Acquisition, polychromatic_acquisition
from qubic_cl.operators.invn import InvN
from qubic_cl.pointing import Pointing
from qubic_cl.scanning import repeat_pointing

NSIDE = 32
WIDTHS = (1, 4, 8, 16)
#: the deterministic Hᵀ at two widths: max |difference| / max |map|
HT_TOL = 1e-15


def _device(width=None, gpu=False):
    base = get_device()
    widths = None if width is None else {np.float32: width, np.float64: width}
    return Device(base.context, base.queue, widths=widths, gpu_path=gpu)


#: label → device: the widths, then the GPU path (its own width, 1)
DEVICES = {f"w{w}": (w, False) for w in WIDTHS} | {"gpu": (None, True)}


@pytest.fixture(scope="module")
def devices():
    return {k: _device(*v) for k, v in DEVICES.items()}


POINTINGS = {"random": lambda: Pointing.random(45, seed=5),
             "repeat": lambda: repeat_pointing(45, 3, seed=5)}


def _acqs(devices, dtype, pointing="random", **kw):
    inst = QubicInstrument(150, detectors=slice(0, 992, 37))
    p = POINTINGS[pointing]()
    return {k: polychromatic_acquisition(inst, p, NSIDE, sub_bands(150, 4, 2), dtype=dtype,
                                         device=d, **kw) for k, d in devices.items()}


def _close(a, b):
    return np.abs(a - b).max() <= HT_TOL * np.abs(a).max()


@pytest.mark.parametrize("pointing", list(POINTINGS))
def test_same_results_at_every_width(devices, dtype, pointing, rng):
    H = _acqs(devices, dtype, pointing)
    assert H["gpu"].samples_per_item == 1 and H["w4"].samples_per_item == 32
    x = rng.normal(size=H["w16"].shapein)
    y = rng.normal(size=H["w16"].shapeout)
    ref_h, ref_t = H["w16"](x), H["w16"].T(y)
    for k, Hk in H.items():
        assert np.array_equal(Hk(x), ref_h), k
        t = Hk.T(y)
        assert np.array_equal(Hk.T(y), t), f"{k}: Hᵀ not reproducible"
        assert _close(ref_t, t), k


def test_batched_and_blocks_at_every_width(devices, dtype, rng):
    H = _acqs(devices, dtype)
    X = rng.normal(size=(3,) + H["w16"].shapein)
    Y = rng.normal(size=(3,) + H["w16"].shapeout)
    sigma = np.linspace(1, 2, H["w16"].ndet) * 1e-17
    ref_h, ref_t = H["w16"].apply_batch(X), H["w16"].apply_transpose_batch(Y)
    ref_b = block_diagonal(H["w16"], sigma)
    for k, Hk in H.items():
        assert np.array_equal(Hk.apply_batch(X), ref_h), k
        assert _close(ref_t, Hk.apply_transpose_batch(Y)), k
        assert _close(ref_b, block_diagonal(Hk, sigma)), k


def test_mixing_build_at_every_width(devices, dtype, rng):
    """CMM: the mixing build's H is the same bits at every width, and a one-hot W gives
    the FMM's TOD and maps bit for bit at each width."""
    inst = QubicInstrument(150, detectors=slice(0, 992, 37))
    p = POINTINGS["random"]()
    sb = sub_bands(150, 4, 2)
    W = np.abs(rng.normal(size=(sb.nsub, 2)))
    onehot = np.eye(2)[sb.map_index]
    s = rng.normal(size=(2, 3, 12 * NSIDE ** 2))
    y = None
    ref = None
    for k, d in devices.items():
        Hm = Acquisition(inst, p, NSIDE, sb.nu, sb.dnu, dtype=dtype, mixing=W, device=d)
        H1 = Acquisition(inst, p, NSIDE, sb.nu, sb.dnu, dtype=dtype, mixing=onehot, device=d)
        Hf = Acquisition(inst, p, NSIDE, sb.nu, sb.dnu, sb.map_index, dtype=dtype, device=d)
        y = rng.normal(size=Hm.shapeout) if y is None else y
        tod = Hm(s)
        ref = (tod, Hm.T(y)) if ref is None else ref
        assert np.array_equal(tod, ref[0]), k
        assert _close(ref[1], Hm.T(y)), k
        assert np.array_equal(H1(s), Hf(s)), k
        assert np.array_equal(H1.T(y), Hf.T(y)), k


def test_invn_at_every_width(devices, dtype, rng):
    """Correlated N⁻¹: a sample's sum does not depend on whether its vector lies at an
    edge of the TOD."""
    sigma = np.linspace(1, 2, 5) * 1e-17
    x = rng.normal(size=(5, 301))
    out = {k: InvN(sigma, 301, 0.1, fknee=1.0, ncorr=7, dtype=dtype, device=d)(x)
           for k, d in devices.items()}
    for k, v in out.items():
        assert np.array_equal(v, out["w16"]), k


def test_gpu_path_adjoint_and_atomic(devices, dtype, rng):
    H = _acqs({"gpu": devices["gpu"]}, dtype)["gpu"]
    Ha = _acqs({"gpu": devices["gpu"]}, dtype, transpose="atomic")["gpu"]
    x = rng.normal(size=H.shapein)
    y = rng.normal(size=H.shapeout)
    lhs, rhs = np.vdot(H(x), y), np.vdot(x, H.T(y))
    assert abs(lhs - rhs) <= (1e-5 if dtype == np.float32 else 1e-12) * abs(lhs)
    assert np.allclose(Ha.T(y), H.T(y), rtol=0, atol=1e-12 * np.abs(H.T(y)).max())


def test_transpose_auto_keeps_the_faster(devices, rng):
    """transpose 'auto' (the GPU path's switch): the first Hᵀ times both modes on its TOD
    and keeps the faster; its maps are those of the mode kept."""
    for k in ("gpu", "w16"):
        H = _acqs({k: devices[k]}, np.float64, transpose="auto")[k]
        y = rng.normal(size=H.shapeout)
        maps = H.T(y)
        assert H.transpose_mode in ("deterministic", "atomic")
        assert set(H.transpose_timings) == {"deterministic", "atomic"}
        assert _close(maps, H.T(y))
        Y = rng.normal(size=(2,) + H.shapeout)
        Hb = _acqs({k: devices[k]}, np.float64, transpose="auto")[k]
        assert _close(Hb.apply_transpose_batch(Y), H.apply_transpose_batch(Y))
        assert Hb.transpose_mode in ("deterministic", "atomic")


def test_width_from_the_device(monkeypatch):
    """On a CPU two registers of the compiler's target per vector, at most 512 bits; the
    device's preferred width where the target is unknown; 1 on the GPU path."""
    base = get_device()
    monkeypatch.delenv(WIDTH_ENV, raising=False)
    d = Device(base.context, base.queue, gpu_path=False)
    w, why = d.width_choice(np.float32)
    assert w in (1, 2, 4, 8, 16) and "device preferred" in why
    assert d.samples_per_item(np.float32) == 8 * w
    expect = {512: (16, 8, "one 512-bit register"), 256: (16, 8, "two 256-bit registers"),
              128: (8, 4, "two 128-bit registers")}
    for bits, (w32, w64, regs) in expect.items():
        d = Device(base.context, base.queue, gpu_path=False)
        d._target_bits, d.preferred_width = bits, lambda dt: 4
        assert d.width_choice(np.float32) == (
            w32, f"{TARGET_NAMES[bits]} target: {regs} per vector; device preferred 4")
        assert d.vector_width(np.float64) == w64
    d = Device(base.context, base.queue, gpu_path=False)
    d._target_bits, d.preferred_width = 0, lambda dt: 4
    assert d.width_choice(np.float32) == (4, "device preferred 4")
    assert d.describe_width(np.float32) == "vector width 4 (device preferred 4)"
    # the GPU path: one sample per work-item
    g = Device(base.context, base.queue, gpu_path=True)
    assert g.vector_width(np.float32) == 1 and g.samples_per_item(np.float32) == 1
    assert "-DQCL_NB=1" in g.options(np.float32)


def test_width_override(monkeypatch):
    base = get_device()
    monkeypatch.setenv(WIDTH_ENV, "8,4")
    d = Device(base.context, base.queue, gpu_path=False)
    assert d.width_choice(np.float32) == (8, f"set by {WIDTH_ENV}=8,4")
    assert d.vector_width(np.float64) == 4
    assert "-DQCL_VW=8" in d.options(np.float32)
    monkeypatch.setenv(WIDTH_ENV, "2")
    d = Device(base.context, base.queue, gpu_path=False)
    assert d.vector_width(np.float32) == d.vector_width(np.float64) == 2
    for bad in ("3", "32", "x", "8,4,2", "-8"):
        monkeypatch.setenv(WIDTH_ENV, bad)
        with pytest.raises(WidthError, match=f"{WIDTH_ENV}=.*1, 2, 4, 8, 16"):
            Device(base.context, base.queue, gpu_path=False).vector_width(np.float32)
