"""The batched acquisition operator: H and Hᵀ on k right-hand sides at once.

``AcquisitionBatch`` is the mixin that gives :class:`~qubic_cl.operators.acquisition.Acquisition`
its batched methods (``apply_batch``, ``apply_transpose_batch``, ``forward_device_batch``,
``transpose_device_batch`` and the layout conversions); it relies on the single-column
state and methods of ``Acquisition`` (device buffers, ``_args``, ``_kernel``, ``_rtau``,
``_transpose_launch``, ``npartials``).

Layouts (kernels/projection_batch.cl, kernels/projection_repeat.cl): maps (nmap, npix,
k, 4), TOD (k, ndet, nsamp_pad), Hᵀ maps (nmap, npix_acc, k, 4). The geometry of each
(detector, sample, sub-frequency, peak) is computed once for the k columns; column c of
every result is bit-identical to the single-RHS method applied to column c.
"""
from __future__ import annotations

import numpy as np

__all__ = ["AcquisitionBatch"]


class AcquisitionBatch:
    """The k-column methods of ``Acquisition`` (module docstring)."""

    def local_columns(self) -> int:
        """Columns one launch of a repeat batched kernel can hold in its __local
        accumulators (3·samples_per_item reals per column and work-item)."""
        per = 3 * self.samples_per_item * self.dtype.itemsize
        return max(1, int(self.device.device.local_mem_size) // per)

    def _scratch(self, kc):
        import pyopencl as cl
        return cl.LocalMemory(3 * self.samples_per_item * self.dtype.itemsize * kc)

    def _check_k(self, k) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k: must be a positive integer (got {k!r})")
        k = int(k)
        if self.npix * k >= 2 ** 31:
            raise ValueError(f"k: {k} columns of {self.npix} pixels overflow the kernels' "
                             "int32 map indices")
        return k

    def _check_device(self, name, a, shape, dtype):
        if a is not None and (tuple(a.shape) != tuple(shape) or a.dtype != dtype):
            raise ValueError(f"{name}: expected a {np.dtype(dtype)} device array of shape "
                             f"{tuple(shape)}, got {a.dtype} {tuple(a.shape)}")

    def _batch_host(self, a, shape, name) -> np.ndarray:
        a = np.asarray(a)
        if a.ndim != len(shape) + 1 or a.shape[1:] != tuple(shape) or a.shape[0] < 1:
            raise ValueError(f"{name}: expected shape (k, {', '.join(map(str, shape))}) "
                             f"with k >= 1, got {a.shape}")
        self._check_k(a.shape[0])
        return a

    def maps_to_device_batch(self, x):
        """(k, *shapein) host maps, i.e. (k, nmap, 3, npix) or (k, 3, npix) when nmap = 1
        → device maps (nmap, npix, k, 4): the k (I, Q, U, 0) of one pixel contiguous."""
        x = self._batch_host(x, self.shapein, "x")
        k = x.shape[0]
        with self.device.timed("transfers"):
            x = x.reshape(k, self.nmap, 3, self.npix)
            il = np.zeros((self.nmap, self.npix, k, 4), self.dtype)
            il[..., :3] = x.transpose(1, 3, 0, 2)
            return self.device.to_device(il)

    def tod_to_device_batch(self, y):
        """(k, ndet, nsamp) host TOD → device TOD (k, ndet, nsamp_pad), zero padding."""
        y = self._batch_host(y, self.shapeout, "y")
        with self.device.timed("transfers"):
            pad = np.zeros((y.shape[0], self.ndet, self.nsamp_pad), self.dtype)
            pad[..., :self.nsamp] = y
            return self.device.to_device(pad)

    def forward_device_batch(self, maps_dev, k, tod_dev=None):
        """H on k columns: device maps (nmap, npix, k, 4) (``maps_to_device_batch``) →
        device TOD (k, ndet, nsamp_pad) (in ``tod_dev`` if given)."""
        k = self._check_k(k)
        dev = self.device
        self._check_device("maps_dev", maps_dev, (self.nmap, self.npix, k, 4), self.dtype)
        self._check_device("tod_dev", tod_dev, (k, self.ndet, self.nsamp_pad), self.dtype)
        if tod_dev is None:
            tod_dev = dev.empty((k, self.ndet, self.nsamp_pad), self.dtype)
        # k = 1: the batched layouts are the single ones; the single kernel keeps its
        # sums in registers (the batched one accumulates in the output rows, or the
        # repeat one in __local memory, in passes of local_columns() columns)
        with dev.timed("kernels"):
            if k == 1:
                kern = self._kernel("project_forward")
                kern(dev.queue, *dev.launch(kern, self.nitems), *self._args(), maps_dev.data,
                     tod_dev.data)
            elif not self.repeated:
                kern = self._kernel("project_forward_batch")
                kern(dev.queue, *dev.launch(kern, self.nitems), *self._args(), maps_dev.data,
                     tod_dev.data, np.int32(k))
            else:
                kern = self._kernel("project_forward_batch")
                kl = self.local_columns()
                for c0 in range(0, k, kl):
                    kp = min(kl, k - c0)
                    kern(dev.queue, (self.nitems,), (1,), *self._args(), maps_dev.data,
                         tod_dev.data, np.int32(k), np.int32(c0), np.int32(kp),
                         self._scratch(kp))
            self._rtau("rtau_forward", tod_dev, tod_dev, k * self.ndet)
        return tod_dev

    def partial_width(self) -> int:
        """Accumulators per (map, pixel, column) of the deterministic batched Hᵀ partial
        maps: 3 (I, Q, U column-major) or, with repeated directions, 4 (pixel-major I, Q, U, 0)."""
        return 4 if self.repeated else 3

    def batch_columns_per_pass(self, k, max_partial_bytes=None) -> int:
        """Columns the deterministic ``transpose_device_batch`` handles per kernel pass:
        all k unless the partial maps, npartials() × nmap × npix_acc × k ×
        partial_width() accumulators, exceed one allocation of the device (or
        ``max_partial_bytes``), or, with repeated directions, the columns exceed
        ``local_columns``."""
        k = self._check_k(k)
        limit = self.device.max_alloc if max_partial_bytes is None else \
            min(int(max_partial_bytes), self.device.max_alloc)
        per_col = self.npartials() * self.nmap * self.npix_acc * self.partial_width() \
            * self.acc_dtype.itemsize
        kc = max(1, min(k, limit // per_col))
        if self.repeated:
            kc = min(kc, self.local_columns())
        return int(kc)

    def transpose_device_batch(self, tod_dev, k, max_partial_bytes=None):
        """Hᵀ on k columns: device TOD (k, ndet, nsamp_pad), zero in the padding → device
        maps (nmap, npix_acc, k, 4) in the accumulator dtype, over the pixel window of
        ``transpose_device``. Deterministic mode: the npartials() partial maps of the
        single form, now k columns wide, reduced in the same order (column c is
        bit-identical to ``transpose_device`` of column c); when the partials of all k
        columns do not fit in one allocation (or in ``max_partial_bytes``), the columns
        are done in passes of ``batch_columns_per_pass`` (the geometry is then computed
        once per pass). The partial maps stay allocated between calls of the same shape
        (``_partials_batch``), as the single form's do. k = 1 (deterministic) runs the
        single form's kernels, faster for one column."""
        k = self._check_k(k)
        self._check_device("tod_dev", tod_dev, (k, self.ndet, self.nsamp_pad), self.dtype)
        with self.device.timed("kernels"):
            return self._transpose_batch_launch(self._rtau_t(tod_dev, k * self.ndet), k,
                                                max_partial_bytes)

    def _transpose_batch_launch(self, tod_dev, k, max_partial_bytes):
        if self.transpose_mode == "auto":
            return self._measured_transpose(
                lambda: self._transpose_batch_launch(tod_dev, k, max_partial_bytes))
        dev = self.device
        if k == 1 and self.transpose_mode != "atomic":
            # one column: the single-RHS kernels (same sums and layout, faster there)
            one = tod_dev.reshape(self.ndet, self.nsamp_pad)
            return self._transpose_launch(one).reshape(self.nmap, self.npix_acc, 1, 4)
        nrow = self.nmap * self.npix_acc
        window = (np.int32(self.pix0), np.int32(self.npix_acc))
        if self.transpose_mode == "atomic":
            out = dev.zeros((self.nmap, self.npix_acc, k, 4), self.acc_dtype)
            kern = self._kernel("project_transpose_atomic_batch")
            if not self.repeated:
                kern(dev.queue, *dev.launch(kern, self.nitems), *self._args(), tod_dev.data,
                     np.int32(k), out.data, *window)
                return out
            kl = self.local_columns()
            for c0 in range(0, k, kl):
                kp = min(kl, k - c0)
                kern(dev.queue, (self.nitems,), (1,), *self._args(), tod_dev.data,
                     np.int32(k), np.int32(c0), np.int32(kp), out.data, *window,
                     self._scratch(kp))
            return out
        out = dev.empty((self.nmap, self.npix_acc, k, 4), self.acc_dtype)
        nq = self.npartials()
        kc = self.batch_columns_per_pass(k, max_partial_bytes)
        n = nrow * kc * self.partial_width()
        part = getattr(self, "_partials_batch", None)
        if part is None or part.shape != (nq, n):
            self._partials_batch = None
            part = self._partials_batch = dev.empty((nq, n), self.acc_dtype)
        kern = self._kernel("project_transpose_partial_batch")
        for c0 in range(0, k, kc):
            kp = min(kc, k - c0)
            npass = nrow * kp * 4          # the kernel zeroes the partials
            extra = (self._scratch(kp),) if self.repeated else ()
            kern(dev.queue, (nq,), (1,), *self._args(), tod_dev.data, np.int32(c0),
                 np.int32(kp), part.data, np.int32(self.nmap), *window, *extra)
            if not self.repeated:           # partials (nrow, 3, kp), column-major
                r = dev.kernel(self.dtype, "reduce_partials_cols")
                r(dev.queue, (npass,), None, part.data, np.int32(nq), np.int64(nrow),
                  np.int32(kp), np.int32(k), np.int32(c0), out.data)
            elif kp == k:
                r = dev.kernel(self.dtype, "reduce_partials")
                r(dev.queue, (npass,), None, part.data, np.int32(nq), np.int64(npass),
                  out.data)
            else:
                r = dev.kernel(self.dtype, "reduce_partials_batch")
                r(dev.queue, (npass,), None, part.data, np.int32(nq), np.int64(nrow),
                  np.int32(kp), np.int32(k), np.int32(c0), out.data)
        return out

    def window_to_maps_batch(self, window, k) -> np.ndarray:
        """(nmap, npix_acc, k, 4) pixel-window maps from ``transpose_device_batch`` →
        host maps (k, *shapein), zero outside the window."""
        k = self._check_k(k)
        window = np.asarray(window)
        if window.shape != (self.nmap, self.npix_acc, k, 4):
            raise ValueError(f"window: expected shape {(self.nmap, self.npix_acc, k, 4)}, "
                             f"got {window.shape}")
        with self.device.timed("transfers"):
            out = np.zeros((k, self.nmap, 3, self.npix), self.dtype)
            out[..., self.pix0:self.pix0 + self.npix_acc] = \
                window[..., :3].transpose(2, 0, 3, 1)
            return out.reshape((k,) + self.shapein)

    def apply_batch(self, x) -> np.ndarray:
        """H on k map sets at once: (k, *shapein) → (k, *shapeout)."""
        x = self._batch_host(x, self.shapein, "x")
        if not np.all(np.isfinite(x)):
            raise ValueError("x: contains NaN or inf")
        k = x.shape[0]
        tod = self.forward_device_batch(self.maps_to_device_batch(x), k).get()
        return tod[..., :self.nsamp]

    def apply_transpose_batch(self, y) -> np.ndarray:
        """Hᵀ on k TOD sets at once: (k, *shapeout) → (k, *shapein)."""
        y = self._batch_host(y, self.shapeout, "y")
        if not np.all(np.isfinite(y)):
            raise ValueError("y: contains NaN or inf")
        k = y.shape[0]
        window = self.transpose_device_batch(self.tod_to_device_batch(y), k).get()
        return self.window_to_maps_batch(window, k)
