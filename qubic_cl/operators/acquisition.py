"""The matrix-free QUBIC acquisition operator H on OpenCL (spec 3-4).

``Acquisition`` holds, for one focal plane and one pointing, everything that does not
grow with (samples × peaks): rotations (11 numbers per sample), per-detector boresight
offsets, per-(detector, sub-frequency) weights and kept-peak lists. The kernels evaluate
every peak direction, pixel and polarization angle on the fly.

Maps are healpy-like ``(3, npix)`` (I, Q, U) in µK_CMB, RING, galactic — or
``(nmap, 3, npix)`` when several maps are seen (one per reconstructed sub-band, or one
per sub-frequency, or, with a mixing matrix, one per sky component); TOD is
``(ndet, nsamp)`` in W. The batched forms (k right-hand sides
at once) are in :mod:`qubic_cl.operators.acquisition_batch`.
"""
from __future__ import annotations

import time

import numpy as np

from .. import constants as C
from ..device import get_device, real_dtype
from ..instrument import beams
from ..instrument.bands import SubBands
from ..instrument.bolometer import rtau_weight
from ..instrument.instrument import QubicInstrument, check_nside
from ..pointing import Pointing
from .acquisition_batch import AcquisitionBatch
from .core import Operator

__all__ = ["Acquisition", "DualBandOperator", "polychromatic_acquisition",
           "dual_band_operator", "repeat_structure", "TRANSPOSE_MODES"]

TRANSPOSE_MODES = ("deterministic", "atomic", "auto")
#: partial maps per compute unit of the deterministic Hᵀ on the GPU path (a work-item
#: each: more keep more of a GPU busy, at one map window of memory each)
GPU_PARTIALS_PER_CU = 4


class Acquisition(AcquisitionBatch, Operator):
    """H = R_τ Σ_j 𝓗_{ν_j}: sky maps → TOD of one focal plane (spec 3.1-3.2, 4.3), R_τ the
    bolometer time response of the sampling period (``instrument.bolometer``; the
    identity, and skipped, at the usual 1 s: ``rtau_w`` = 0).

    Sub-frequency j sees either one input map, map_index[j] (frequency map-making,
    FMM: H x = Σ_j Δν_j 𝓗_{ν_j} x_{m(j)}), or a weighted sum of component maps given by
    a mixing matrix W (component map-making, CMM: H s = Σ_j Δν_j 𝓗_{ν_j} Σ_c W[j, c] s_c).
    FMM is the one-hot W[j, c] = 1 if c = map_index[j] else 0, and that W gives the
    map_index path's TOD and maps bit for bit (the kernels skip zero weights and multiply
    the peak values by W[j, c] = 1 exactly).

    Parameters
    ----------
    instrument : QubicInstrument (band, detectors, kmax, fraction).
    pointing : Pointing with nsamp samples.
    nside : HEALPix resolution of the maps (power of 2, <= 8192).
    nu, dnu : (nfreq,) sub-frequencies and their integration widths Δν_j [Hz]. A
        monochromatic H is nu=[ν], dnu=[Δν].
    map_index : (nfreq,) int, which input map each sub-frequency sees (default all 0:
        H_i = Σ_j Δν_j 𝓗_{ν_j} applied to one map). ``nmap = max(map_index) + 1``.
        Not with ``mixing``.
    dtype : float32 (default) or float64, used in the kernels and for the returned arrays.
    transpose : 'deterministic' (default: per-work-item partial maps reduced in a fixed
        order, bit-identical run to run on a given device and vector width), 'atomic'
        (compare-and-swap additions, not bit-reproducible) or 'auto' (the first Hᵀ times
        one of each on its TOD and keeps the faster: ``transpose_mode`` then tells which,
        ``transpose_timings`` the seconds; for GPUs, where one work-item per sample with
        atomics usually beats a few partial maps). Map sums are accumulated in float64
        whenever the device supports it.
    grouping : exploit repeated directions (default True). When the rotations repeat
        with a period S (sample t = i + h·S is copy h of direction i, every copy with
        the same R_t bit for bit: the ``repeat`` strategy, S = n_r, one copy per HWP
        angle), the repeat kernels evaluate each peak's pixel, 2ψ and gather (H) or
        scatter (Hᵀ) once per direction for all its copies (kernels/projection_repeat.cl).
        Results then differ from the generic kernels at rounding level only (another,
        still deterministic, order of the sums). ``period``, ``ncopy`` and ``repeated``
        tell what was found; False forces the generic kernels.
    mixing : (nfreq, ncomp) real, the mixing matrix W (not with ``map_index``):
        W[j, c] is the weight of component map c in the sky that sub-frequency j sees,
        dimensionless (the SED of component c at ν_j relative to its reference
        frequency, in µK_CMB: 1 for the CMB, a_d(ν_j; β) for dust, see
        ``qubic_cl.sky.seds``); the component maps are then the input, ``nmap = ncomp``
        maps (ncomp, 3, npix) (or (3, npix) when ncomp = 1) in µK_CMB at their reference
        frequencies, and Hᵀ returns maps of the same shape. W is used in the working
        dtype; ``set_mixing`` changes it without rebuilding the geometry. The kernels are
        the mixing build (-DQCL_MIXING=1) of the same sources; every application path
        (single, batched, repeated directions, deterministic and atomic Hᵀ) supports it.
        The FMM preconditioner blocks (``mapmaking.blocks``) do not: those of a
        mixing acquisition are in ``qubic_cl.cmm.blocks``.

    The methods on k columns at once (``apply_batch``, ``apply_transpose_batch``,
    ``forward_device_batch``, ``transpose_device_batch``, ...) come from
    :class:`~qubic_cl.operators.acquisition_batch.AcquisitionBatch`.
    """

    def __init__(self, instrument: QubicInstrument, pointing: Pointing, nside: int, nu, dnu,
                 map_index=None, dtype=np.float32, transpose: str = "deterministic",
                 device=None, grouping: bool = True, mixing=None):
        if not isinstance(instrument, QubicInstrument):
            raise TypeError("instrument: expected a QubicInstrument")
        if not isinstance(pointing, Pointing):
            raise TypeError("pointing: expected a Pointing")
        self.nside = check_nside(nside)
        self.npix = 12 * self.nside ** 2
        self.dtype = real_dtype(dtype)
        if transpose not in TRANSPOSE_MODES:
            raise ValueError(f"transpose: must be one of {TRANSPOSE_MODES} (got {transpose!r})")
        self.transpose_mode = transpose
        #: {mode: seconds} of the 'auto' choice, once made
        self.transpose_timings = {}
        nu = np.atleast_1d(np.asarray(nu, float))
        dnu = np.atleast_1d(np.asarray(dnu, float))
        if nu.ndim != 1 or nu.shape != dnu.shape or nu.size == 0:
            raise ValueError("nu, dnu: must be 1-d of equal non-zero length "
                             f"(got {nu.shape}, {dnu.shape})")
        if np.any(nu <= 0) or np.any(dnu <= 0) or not np.all(np.isfinite(nu + dnu)):
            raise ValueError("nu, dnu: frequencies and widths must be finite and > 0 (Hz)")
        if np.any((nu < 1e9) | (nu > 1e13)):
            raise ValueError(f"nu: frequencies are in Hz and must lie in [1e9, 1e13] (got {nu})")
        self.nu, self.dnu = nu, dnu
        #: (nfreq, ncomp) float64 mixing matrix W, or None (FMM: ``map_index``)
        self.mixing = None
        if mixing is not None:
            if map_index is not None:
                raise ValueError("map_index, mixing: give one or the other (FMM: which "
                                 "map each sub-frequency sees; CMM: the mixing matrix)")
            self.mixing = self._check_mixing(mixing)
            #: (nfreq,) int map seen by each sub-frequency (FMM), None with ``mixing``
            self.map_index = None
            self.nmap = self.mixing.shape[1]
        else:
            map_index = np.zeros(nu.size, int) if map_index is None \
                else np.asarray(map_index, int)
            if map_index.shape != nu.shape or map_index.min() < 0:
                raise ValueError("map_index: must be non-negative integers, one per "
                                 "sub-frequency")
            self.map_index = map_index
            self.nmap = int(map_index.max()) + 1
        self.instrument, self.pointing = instrument, pointing
        self.ndet, self.nsamp = instrument.ndet, pointing.nsamp
        self.shapein = (3, self.npix) if self.nmap == 1 else (self.nmap, 3, self.npix)
        self.shapeout = (self.ndet, self.nsamp)
        self.device = device if device is not None else get_device()
        #: samples one projection work-item handles (the device's vector width × vectors
        #: per work-item); the device TOD are padded to it
        self.samples_per_item = self.device.samples_per_item(self.dtype)
        self.nsamp_pad = -(-self.nsamp // self.samples_per_item) * self.samples_per_item
        #: dtype of the Hᵀ map accumulators (float64 when the device has it)
        self.acc_dtype = self.device.acc_dtype(self.dtype)
        self.grouping = bool(grouping)
        #: w of the bolometer response R_τ for this sampling period (0: R_τ = identity)
        self.rtau_w = rtau_weight(pointing.period)
        self._prepare()

    # --- host-side, time-independent preparation ------------------------------------
    def _prepare(self):
        inst, dt = self.instrument, self.dtype
        R = self.pointing.galactic_to_instrument()
        rot = np.empty((11, self.nsamp_pad))
        rot[:9, :self.nsamp] = R.reshape(-1, 9).T
        a4 = np.radians(4 * self.pointing.angle_hwp)
        rot[9, :self.nsamp], rot[10, :self.nsamp] = np.cos(a4), np.sin(a4)
        rot[:, self.nsamp:] = rot[:, self.nsamp - 1:self.nsamp]   # padding: any valid sample
        #: period S of the repeated directions and copies per direction G = ⌈nsamp / S⌉
        #: (0 and 1 when none, or grouping is off); the rotations as the kernels see them
        self.period, self.ncopy = repeat_structure(rot[:9, :self.nsamp].astype(dt)) \
            if self.grouping else (0, 1)
        nf = self.nu.size
        weight = np.empty((self.ndet, nf))
        counts = np.empty((self.ndet, nf), np.int64)
        codes = [[None] * nf for _ in range(self.ndet)]
        self.peaks = []
        for j, (nu, dnu) in enumerate(zip(self.nu, self.dnu)):
            pk = inst.peaks(nu, self.nside)
            self.peaks.append(pk)
            norm = beams.peak_solid_angle(nu) / (4 * np.pi / self.npix) * inst.horns.nhorn
            # ½ from the polarizer (I' + Q')/2
            weight[:, j] = 0.5 * norm * inst.tod_factor(nu, dnu, self.nside)
            counts[:, j] = pk.counts
            for d in range(self.ndet):
                codes[d][j] = pk.code[pk.of(d)]
        self.npeak_total = int(counts.sum())
        self.pix0, self.npix_acc = self._pixel_window()
        start = np.concatenate([[0], np.cumsum(counts.ravel())])
        flat = np.concatenate([c for row in codes for c in row]).astype(np.int32)
        lam = C.c / self.nu / inst.horns.spacing
        inv2s2 = 1.0 / (2 * beams.primary_sigma(self.nu) ** 2)
        a = np.radians(inst.horns.angle)
        self._cos_a, self._sin_a = dt.type(np.cos(a)), dt.type(np.sin(a))
        dev = self.device
        self._buf = dict(
            rot=dev.to_device(rot, dt), det_n=dev.to_device(inst.boresight_offset, dt),
            weight=dev.to_device(weight, dt), pk_start=dev.to_device(start, np.int32),
            pk_code=dev.to_device(flat if flat.size else np.zeros(1, np.int32), np.int32),
            freq_par=dev.to_device(np.stack([lam, inv2s2], -1), dt),
            freq_map=dev.to_device(np.zeros(self.nu.size, int) if self.map_index is None
                                   else self.map_index, np.int32))
        if self.mixing is not None:
            self._buf["mixing"] = dev.to_device(self.mixing, dt)
        self.weight = weight
        self._buf["pk_table"] = self._peak_table()

    def _peak_table(self):
        """Device table (npeak, 12) of the time-independent part of every kept peak
        (direction, local basis, value), computed once by the ``make_peaks`` kernel with the
        projections' own arithmetic (kernels/peaks.cl)."""
        dev, b = self.device, self._buf
        table = dev.empty((max(self.npeak_total, 1), 12), self.dtype)
        if self.npeak_total:
            k = dev.kernel(self.dtype, "make_peaks")
            k(dev.queue, (self.ndet,), None, b["det_n"].data, np.int32(self.ndet),
              b["weight"].data, b["pk_start"].data, b["pk_code"].data, b["freq_par"].data,
              np.int32(self.nu.size), np.int32(self.instrument.kmax), self._cos_a,
              self._sin_a, table.data)
        return table

    def _pixel_window(self):
        """RING pixel range [pix0, pix0 + n) that any kept peak can reach.

        Every peak lies within θ_max (largest kept peak angle from the boresight, all
        sub-frequencies) of a boresight; the boresights span galactic z in
        [z_lo, z_hi], so peaks stay between the rings at colatitudes
        acos(z_hi) − θ_max and acos(z_lo) + θ_max. One extra ring on each side and two
        pixel sizes of margin absorb pixel extents and float32 rounding. Hᵀ only
        accumulates (and zeroes, and reduces) this window.
        """
        import healpy as hp
        zb = self.pointing.boresight()[:, 2]
        tmax = max(float(pk.theta.max()) for pk in self.peaks if pk.theta.size) \
            if self.npeak_total else 0.0
        margin = 2 * hp.nside2resol(self.nside)
        th_lo = max(0.0, np.arccos(np.clip(zb.max(), -1, 1)) - tmax - margin)
        th_hi = min(np.pi, np.arccos(np.clip(zb.min(), -1, 1)) + tmax + margin)
        rings = np.arange(1, 4 * self.nside)
        start, count, cth, _, _ = hp.ringinfo(self.nside, rings)
        inside = np.nonzero((np.arccos(cth) >= th_lo) & (np.arccos(cth) <= th_hi))[0]
        if inside.size == 0:
            return 0, self.npix
        r0 = max(inside[0] - 1, 0)
        r1 = min(inside[-1] + 1, rings.size - 1)
        pix0 = int(start[r0])
        return pix0, int(start[r1] + count[r1] - pix0)

    @property
    def repeated(self) -> bool:
        """Whether the projections run the repeat kernels (repeated directions)."""
        return self.period > 0

    @property
    def nitems(self) -> int:
        """Work-items of one projection launch: (detector, sample block) pairs, or
        (detector, block of directions) pairs for the repeat kernels."""
        if self.repeated:
            return self.ndet * (-(-self.period // self.samples_per_item))
        return self.ndet * self.nsamp_pad // self.samples_per_item

    def repeat_args(self) -> list:
        """The arguments the repeat kernels take after ``kernel_args``: nsamp, period,
        copies per direction."""
        return [np.int32(self.nsamp), np.int32(self.period), np.int32(self.ncopy)]

    def _args(self) -> list:
        """Leading arguments of the projection kernels this acquisition runs."""
        return (self.kernel_args() + self.mixing_args()
                + (self.repeat_args() if self.repeated else []))

    # --- mixing matrix (component map-making) -----------------------------------------
    def _check_mixing(self, mixing) -> np.ndarray:
        """``mixing`` validated: a finite real (nfreq, ncomp) array, ncomp >= 1, finite in
        the working dtype too; returned as a float64 copy."""
        if np.iscomplexobj(mixing):
            raise ValueError("mixing: must be real")
        try:
            W = np.array(mixing, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"mixing: expected a real (nfreq, ncomp) array, got "
                             f"{type(mixing).__name__}") from None
        if W.ndim != 2 or W.shape[0] != self.nu.size or W.shape[1] < 1:
            raise ValueError(f"mixing: expected shape (nfreq, ncomp) = ({self.nu.size}, "
                             f"ncomp >= 1), got {W.shape}")
        with np.errstate(over="ignore"):
            if not (np.all(np.isfinite(W)) and np.all(np.isfinite(W.astype(self.dtype)))):
                raise ValueError(f"mixing: must be finite (in {self.dtype.name} too)")
        return W

    def set_mixing(self, mixing):
        """Replace the mixing matrix W (same shape (nfreq, ncomp); e.g. a new spectral
        index β), keeping the geometry (peaks, pointing, buffers): only W is uploaded."""
        if self.mixing is None:
            raise ValueError("mixing: this acquisition was built with map_index (FMM); "
                             "build it with mixing=W to set a mixing matrix")
        W = self._check_mixing(mixing)
        if W.shape != self.mixing.shape:
            raise ValueError(f"mixing: expected shape {self.mixing.shape} (ncomp cannot "
                             f"change), got {W.shape}")
        self._buf["mixing"].set(np.ascontiguousarray(W, self.dtype))
        self.mixing = W

    def mixing_args(self) -> list:
        """The arguments the mixing build of the projection kernels takes after
        ``kernel_args``: W (nfreq, ncomp) in the working dtype and ncomp; none for FMM."""
        if self.mixing is None:
            return []
        return [self._buf["mixing"].data, np.int32(self.nmap)]

    def _kernel(self, name: str):
        """Projection kernel ``name`` (its repeat twin when the directions repeat) of the
        program variant this acquisition runs: the mixing build with a mixing matrix."""
        defines = ("-DQCL_MIXING=1",) if self.mixing is not None else ()
        return self.device.kernel(self.dtype, self._name(name), defines)

    def _name(self, name: str) -> str:
        """project_<x> → project_<x>, or its project_..._repeat... twin for a pointing of
        repeated directions."""
        if not self.repeated:
            return name
        return {"project_forward": "project_forward_repeat",
                "project_forward_batch": "project_forward_repeat_batch",
                "project_transpose_partial": "project_transpose_repeat_partial",
                "project_transpose_atomic": "project_transpose_repeat_atomic",
                "project_transpose_partial_batch": "project_transpose_repeat_partial_batch",
                "project_transpose_atomic_batch": "project_transpose_repeat_atomic_batch",
                }[name]

    def kernel_args(self) -> list:
        """The leading arguments every projection kernel takes (the device-side
        description of the acquisition: rotations, detectors, weights, peak lists,
        frequencies, horn-array orientation, nside, and the table of the peaks'
        time-independent part)."""
        b = self._buf
        return [b["rot"].data, np.int32(self.nsamp_pad), b["det_n"].data, np.int32(self.ndet),
                b["weight"].data, b["pk_start"].data, b["pk_code"].data, b["freq_par"].data,
                b["freq_map"].data, np.int32(self.nu.size), np.int32(self.instrument.kmax),
                self._cos_a, self._sin_a, np.int32(self.nside), np.int32(self.npix),
                b["pk_table"].data]

    @property
    def nevaluations(self) -> int:
        """Number of (detector, sample, sub-frequency, peak) evaluations per application."""
        return self.npeak_total * self.nsamp

    # --- device-level application ---------------------------------------------------
    def forward_device(self, maps_dev, tod_dev=None):
        """maps_dev: device array (nmap, npix, 4) (see ``maps_to_device``) → device TOD
        (ndet, nsamp_pad)."""
        dev = self.device
        if tod_dev is None:
            tod_dev = dev.empty((self.ndet, self.nsamp_pad), self.dtype)
        k = self._kernel("project_forward")
        with dev.timed("kernels"):
            k(dev.queue, *dev.launch(k, self.nitems), *self._args(), maps_dev.data, tod_dev.data)
            self._rtau("rtau_forward", tod_dev, tod_dev, self.ndet)
        return tod_dev

    def transpose_device(self, tod_dev):
        """tod_dev: device TOD (ndet, nsamp_pad), zero in the padding → device maps
        (nmap, npix_acc, 4) (I, Q, U, unused) of the RING pixels
        [pix0, pix0 + npix_acc) (the only ones the peaks reach), in the accumulator dtype
        (float64 when the device supports it). ``tod_dev`` is not modified."""
        with self.device.timed("kernels"):
            return self._transpose_launch(self._rtau_t(tod_dev, self.ndet))

    def _rtau(self, name, x_dev, y_dev, nrow):
        """R_τ (``rtau_forward``) or R_τᵀ (``rtau_transpose``) of the nrow padded rows of
        x_dev into y_dev (instrument.bolometer; nothing when R_τ is the identity)."""
        if self.rtau_w:
            dev = self.device
            dev.kernel(self.dtype, name)(dev.queue, (nrow,), None, x_dev.data, y_dev.data,
                                         self.dtype.type(self.rtau_w), np.int32(self.nsamp),
                                         np.int32(self.nsamp_pad))

    def _rtau_t(self, tod_dev, nrow):
        """R_τᵀ of a device TOD into a scratch array (the input is left as it is), or the
        TOD itself when R_τ is the identity."""
        if not self.rtau_w:
            return tod_dev
        out = getattr(self, "_rtau_scratch", None)
        if out is None or out.shape != tod_dev.shape:
            out = self._rtau_scratch = self.device.empty(tod_dev.shape, self.dtype)
        self._rtau("rtau_transpose", tod_dev, out, nrow)
        return out

    def _measured_transpose(self, run):
        """transpose 'auto': ``run()`` (an Hᵀ launch under ``transpose_mode``) timed once
        in each mode, after an untimed first launch (builds), the faster kept as
        ``transpose_mode``; its result returned."""
        q, out = self.device.queue, {}
        for mode in ("deterministic", "atomic"):
            self.transpose_mode = mode
            run()
            q.finish()
            t = time.perf_counter()
            out[mode] = run()
            q.finish()
            self.transpose_timings[mode] = time.perf_counter() - t
        self.transpose_mode = min(self.transpose_timings, key=self.transpose_timings.get)
        return out[self.transpose_mode]

    def _transpose_launch(self, tod_dev):
        if self.transpose_mode == "auto":
            return self._measured_transpose(lambda: self._transpose_launch(tod_dev))
        dev = self.device
        n = self.nmap * self.npix_acc * 4
        out = dev.empty((self.nmap, self.npix_acc, 4), self.acc_dtype)
        window = (np.int32(self.pix0), np.int32(self.npix_acc))
        if self.transpose_mode == "atomic":
            out.fill(0)
            k = self._kernel("project_transpose_atomic")
            k(dev.queue, *dev.launch(k, self.nitems),
              *self._args(), tod_dev.data, out.data, *window)
            return out
        nq = self.npartials()
        part = getattr(self, "_partials", None)
        if part is None or part.shape[0] != nq:
            part = self._partials = dev.empty((nq, n), self.acc_dtype)
        # the kernel zeroes the partials
        k = self._kernel("project_transpose_partial")
        k(dev.queue, (nq,), (1,), *self._args(), tod_dev.data, part.data,
          np.int32(self.nmap), *window)
        r = dev.kernel(self.dtype, "reduce_partials")
        r(dev.queue, (n,), None, part.data, np.int32(nq), np.int64(n), out.data)
        return out

    def npartials(self) -> int:
        """Number of partial maps of the deterministic H^T: one per compute unit (on the
        GPU path GPU_PARTIALS_PER_CU per compute unit), as many as fit in a single
        allocation."""
        per = self.nmap * self.npix_acc * 4 * self.acc_dtype.itemsize
        nq = self.device.compute_units * (GPU_PARTIALS_PER_CU if self.device.gpu_path else 1)
        nq = max(1, min(nq, self.device.max_alloc // per))
        return int(min(nq, max(1, self.nitems)))

    # --- host-level application -----------------------------------------------------
    def maps_to_device(self, x):
        """(3, npix) or (nmap, 3, npix) host maps → interleaved device maps (nmap, npix, 4),
        the 4th component zero (one aligned vector load per pixel in the kernel)."""
        with self.device.timed("transfers"):
            x = np.asarray(x).reshape(self.nmap, 3, self.npix)
            il = np.zeros((self.nmap, self.npix, 4), self.dtype)
            il[..., :3] = x.transpose(0, 2, 1)
            return self.device.to_device(il)

    def tod_to_device(self, y):
        """(ndet, nsamp) host TOD → padded device TOD (ndet, nsamp_pad)."""
        pad = np.zeros((self.ndet, self.nsamp_pad), self.dtype)
        pad[:, :self.nsamp] = y
        return self.device.to_device(pad)

    def _apply(self, x):
        tod = self.forward_device(self.maps_to_device(x)).get()
        return tod[:, :self.nsamp]

    def _apply_transpose(self, y):
        return self.window_to_maps(self.transpose_device(self.tod_to_device(y)).get())

    def window_to_maps(self, window) -> np.ndarray:
        """(nmap, npix_acc, 4) pixel-window maps from ``transpose_device`` → full-sky maps of
        ``shapein`` (zero outside the window)."""
        with self.device.timed("transfers"):
            out = np.zeros((self.nmap, 3, self.npix), self.dtype)
            out[:, :, self.pix0:self.pix0 + self.npix_acc] = window[..., :3].transpose(0, 2, 1)
            return out.reshape(self.shapein)

    def coverage(self, first_only: bool = True) -> np.ndarray:
        """(npix,) coverage map: I component of Hᵀ applied to a TOD of ones (spec 3.5),
        of the first (lowest) sub-frequency alone by default, as the reference does."""
        acq = self
        if first_only and self.nu.size > 1:
            acq = Acquisition(self.instrument, self.pointing, self.nside, self.nu[:1],
                              self.dnu[:1], dtype=self.dtype,
                              transpose=self.transpose_mode, device=self.device,
                              grouping=self.grouping)
        maps = acq._apply_transpose(np.ones((self.ndet, self.nsamp)))
        return maps.reshape(acq.nmap, 3, acq.npix)[:, 0].sum(axis=0)


def repeat_structure(rot, max_tries: int = 8):
    """(period S, copies G) of rotations ``rot`` (9, nsamp) that repeat exactly with
    period S (column t equal to column t − S for every t >= S) with at least two copies
    of every direction (2 S <= nsamp), G = ⌈nsamp / S⌉; (0, 1) when there is none. The
    candidates are the first ``max_tries`` columns equal to column 0; the smallest
    period that holds wins."""
    rot = np.asarray(rot)
    n = rot.shape[1]
    if n < 2:
        return 0, 1
    same = np.flatnonzero(np.all(rot[:, 1:n // 2 + 1] == rot[:, :1], axis=0))
    for s in same[:max_tries] + 1:
        s = int(s)
        if np.array_equal(rot[:, s:], rot[:, :n - s]):
            return s, -(-n // s)
    return 0, 1


def polychromatic_acquisition(instrument: QubicInstrument, pointing: Pointing, nside: int,
                              subbands: SubBands, per_subfrequency_maps: bool = False,
                              **kw) -> Acquisition:
    """H for one band with ``subbands.nrec`` maps: TOD = Σ_i Σ_{j∈G_i} Δν_ij 𝓗_{ν_ij} s_i
    (spec 4.2-4.3); with ``per_subfrequency_maps`` one input map per ν_j (nmap = nsub)."""
    if subbands.band != instrument.band:
        raise ValueError(f"subbands: band {subbands.band} does not match the instrument's "
                         f"{instrument.band} GHz")
    index = np.arange(subbands.nsub) if per_subfrequency_maps else subbands.map_index
    return Acquisition(instrument, pointing, nside, subbands.nu, subbands.dnu, index, **kw)


class DualBandOperator(Operator):
    """The dual-band system: nmaps maps → [TOD_150; TOD_220].

    Input ``(nmaps, 3, npix)``, nmaps = nrec_150 + nrec_220: the first ``acq150.nmap``
    maps are the 150-band sub-bands, the others the 220-band ones. Output
    ``(ndet_150 + ndet_220, nsamp)``.
    """

    def __init__(self, acq150: Acquisition, acq220: Acquisition):
        if acq150.nsamp != acq220.nsamp or acq150.nside != acq220.nside:
            raise ValueError("acq150, acq220: must share pointing length and nside")
        if acq150.dtype != acq220.dtype:
            raise ValueError("acq150, acq220: must share the dtype")
        self.bands = (acq150, acq220)
        self.nmaps = acq150.nmap + acq220.nmap
        self.npix, self.dtype = acq150.npix, acq150.dtype
        self.shapein = (self.nmaps, 3, self.npix)
        self.shapeout = (acq150.ndet + acq220.ndet, acq150.nsamp)

    def _split(self, x):
        n1 = self.bands[0].nmap
        return x[:n1], x[n1:]

    def _apply(self, x):
        parts = [acq._apply(xi.reshape(acq.shapein)) for acq, xi in zip(self.bands, self._split(x))]
        return np.concatenate(parts, axis=0)

    def _apply_transpose(self, y):
        n1 = self.bands[0].ndet
        out = [acq._apply_transpose(yi).reshape(acq.nmap, 3, self.npix)
               for acq, yi in zip(self.bands, (y[:n1], y[n1:]))]
        return np.concatenate(out, axis=0)


def dual_band_operator(inst150: QubicInstrument, inst220: QubicInstrument,
                       pointing: Pointing, nside: int, sub150: SubBands, sub220: SubBands,
                       **kw) -> DualBandOperator:
    """The dual-band operator from the two instruments and their sub-bands (nmaps = the
    sum of both bands' nrec)."""
    return DualBandOperator(polychromatic_acquisition(inst150, pointing, nside, sub150, **kw),
                            polychromatic_acquisition(inst220, pointing, nside, sub220, **kw))
