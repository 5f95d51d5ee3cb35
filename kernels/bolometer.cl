/* Bolometer time response R_tau (spec 3.1), applied after the projection kernels:
 * per row (a detector's TOD, or row c*ndet + d of a batch), over its first nsamp samples,
 *     y[0] = x[0],  y[i] = w y[i-1] + (1 - w) x[i],   w = exp(-period / tau),
 * and its exact transpose
 *     z[i] = x[i] + w z[i+1] (z[nsamp] = 0),  y[i] = (1 - w) z[i] (i >= 1),  y[0] = z[0].
 * x and y are (nrow, nsamp_pad), y zero in the padding; y may be x (each sample is read
 * before it is written). One work-item per row: a sequential recursion, deterministic. */
__kernel void rtau_forward(__global const real *x, __global real *y, const real w,
                           const int nsamp, const int nsamp_pad)
{
    const size_t r = get_global_id(0);
    const __global real *xr = x + r * (size_t)nsamp_pad;
    __global real *yr = y + r * (size_t)nsamp_pad;
    const real a = (real)1 - w;
    real prev = xr[0];
    yr[0] = prev;
    for (int i = 1; i < nsamp; i++) {
        prev = w * prev + a * xr[i];
        yr[i] = prev;
    }
    for (int i = nsamp; i < nsamp_pad; i++) yr[i] = 0;
}

__kernel void rtau_transpose(__global const real *x, __global real *y, const real w,
                             const int nsamp, const int nsamp_pad)
{
    const size_t r = get_global_id(0);
    const __global real *xr = x + r * (size_t)nsamp_pad;
    __global real *yr = y + r * (size_t)nsamp_pad;
    const real a = (real)1 - w;
    real z = 0;
    for (int i = nsamp - 1; i >= 1; i--) {
        z = xr[i] + w * z;
        yr[i] = a * z;
    }
    yr[0] = xr[0] + w * z;
    for (int i = nsamp; i < nsamp_pad; i++) yr[i] = 0;
}
