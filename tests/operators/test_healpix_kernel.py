"""The kernel's RING vec2pix against healpy, including poles and ring boundaries."""
import healpy as hp
import numpy as np
import pytest

from qubic_cl.device import get_device

NSIDES = [1, 2, 4, 8, 16, 64, 256, 1024, 4096, 8192]


def kernel_vec2pix(nside, vec, dtype):
    dev = get_device()
    vw = dev.vector_width(dtype)
    n = vec.shape[1]
    npad = -(-n // vw) * vw
    v = np.zeros((3, npad))
    v[2] = 1.0
    v[:, :n] = vec
    out = dev.empty(npad, np.int32)
    k = dev.kernel(dtype, "vec2pix_ring")
    k(dev.queue, (npad // vw,), None, np.int32(nside), dev.to_device(v, dtype).data, out.data)
    return out.get()[:n]


def special_directions(nside):
    """Poles, ring z = ±2/3, pixel-boundary latitudes and longitudes, φ = 0 and ±π."""
    z = [1.0, -1.0, 2 / 3, -2 / 3, 0.0, 0.99, -0.99, 1 - 1e-12, -1 + 1e-12]
    z += list(1 - (np.arange(1, min(nside, 8) + 1) / nside) ** 2 / 3)      # cap ring edges
    z += list(np.linspace(-2 / 3, 2 / 3, 9))
    phi = [0.0, np.pi, -np.pi, np.pi / 2, -np.pi / 2, np.pi / 4, np.pi / (4 * nside), 1e-15, -1e-15]
    zz, pp = np.meshgrid(z, phi)
    zz, pp = zz.ravel(), pp.ravel()
    s = np.sqrt(np.clip(1 - zz ** 2, 0, None))
    return np.stack([s * np.cos(pp), s * np.sin(pp), zz])


def random_directions(rng, n):
    v = rng.normal(size=(3, n))
    return v / np.linalg.norm(v, axis=0)


@pytest.mark.parametrize("nside", NSIDES)
def test_vec2pix_float64_exact(nside, rng):
    v = np.concatenate([random_directions(rng, 40000), special_directions(nside)], axis=1)
    got = kernel_vec2pix(nside, v, np.float64)
    assert np.array_equal(got, hp.vec2pix(nside, *v))


@pytest.mark.parametrize("nside", NSIDES)
def test_vec2pix_float32_boundary_flips_only(nside, rng):
    """float32 directions round differently: rare boundary flips to an adjacent pixel."""
    v = random_directions(rng, 40000).astype(np.float32).astype(np.float64)
    got = kernel_vec2pix(nside, v, np.float32)
    ref = hp.vec2pix(nside, *v)
    bad = got != ref
    assert bad.mean() < 2e-6 * nside + 1e-4
    if bad.any():
        # every flipped pixel is a neighbour of the right one
        neigh = hp.get_all_neighbours(nside, ref[bad])
        assert np.all(np.any(neigh == got[bad], axis=0))
    s = special_directions(nside)
    assert np.all((kernel_vec2pix(nside, s, np.float32) >= 0) &
                  (kernel_vec2pix(nside, s, np.float32) < 12 * nside ** 2))
