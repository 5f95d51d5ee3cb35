/* Inverse noise covariance N^-1 of the TOD (spec 5.2): per detector d, a symmetric
 * band-Toeplitz matrix with first row 2^expo[d] coef[d, 0..ncorr] (0 beyond ncorr),
 * truncated at the edges of the TOD:
 *     y[d, t] = 2^expo[d] sum_{|j| <= ncorr, 0 <= t + j < nsamp} coef[d, |j|] x[d, t + j]
 * for t < nsamp, and y[d, t] = 0 in the padding nsamp <= t < nsamp_pad. The power of 2
 * keeps coef of order 1: 1/sigma^2 in W^-2 (~1e38 or more) overflows float32 even where
 * y does not. ncorr = 0 is the white (diagonal) case. x and y are (ndet, nsamp_pad),
 * nsamp_pad a multiple of VW; x is never read in its padding. One work-item per
 * (detector, VW consecutive samples): vector loads in the interior, a scalar loop near
 * the edges; a sample's sum is the same at every width (a block near an edge computes
 * its interior samples as the vector lanes do).
 * Batched form (invn_band_toeplitz_batch): x and y are (k, ndet, nsamp_pad), row
 * r = c·ndet + d of column c uses detector d's coefficients; one work-item per (row, VW
 * samples), each computing exactly what invn_band_toeplitz computes for that row. */
inline void qcl_invn_block(const __global real *xd, __global real *yd,
                           const __global real *c, const int e, const int t0,
                           const int ncorr, const int nsamp)
{
    if (t0 >= ncorr && t0 + VW + ncorr <= nsamp) {
        realv acc = c[0] * vloadv(0, xd + t0);
        for (int j = 1; j <= ncorr; j++)
            acc += c[j] * (vloadv(0, xd + t0 - j) + vloadv(0, xd + t0 + j));
        vstorev(ldexp(acc, e), 0, yd + t0);
        return;
    }
    for (int l = 0; l < VW; l++) {
        const int t = t0 + l;
        real acc = 0;
        if (t < nsamp && t >= ncorr && t + ncorr < nsamp) {
            /* a sample with its whole band inside the TOD: the arithmetic of the vector
             * lanes above, so that y does not depend on the vector width */
            acc = c[0] * xd[t];
            for (int j = 1; j <= ncorr; j++) acc += c[j] * (xd[t - j] + xd[t + j]);
        } else if (t < nsamp) {
            acc = c[0] * xd[t];
            for (int j = 1; j <= ncorr; j++) {
                if (t - j >= 0) acc += c[j] * xd[t - j];
                if (t + j < nsamp) acc += c[j] * xd[t + j];
            }
        }
        yd[t] = ldexp(acc, e);
    }
}

__kernel void invn_band_toeplitz(__global const real *x, __global real *y,
                                 __global const real *coef, __global const int *expo,
                                 const int ncorr, const int nsamp, const int nsamp_pad)
{
    const size_t gid = get_global_id(0);
    const size_t nblk = (size_t)(nsamp_pad / VW);
    const size_t d = gid / nblk;
    const int t0 = (int)(gid % nblk) * VW;
    qcl_invn_block(x + d * (size_t)nsamp_pad, y + d * (size_t)nsamp_pad,
                   coef + d * (size_t)(ncorr + 1), expo[d], t0, ncorr, nsamp);
}

__kernel void invn_band_toeplitz_batch(__global const real *x, __global real *y,
                                       __global const real *coef, __global const int *expo,
                                       const int ncorr, const int nsamp, const int nsamp_pad,
                                       const int ndet)
{
    const size_t gid = get_global_id(0);
    const size_t nblk = (size_t)(nsamp_pad / VW);
    const size_t r = gid / nblk;
    const size_t d = r % (size_t)ndet;
    const int t0 = (int)(gid % nblk) * VW;
    qcl_invn_block(x + r * (size_t)nsamp_pad, y + r * (size_t)nsamp_pad,
                   coef + d * (size_t)(ncorr + 1), expo[d], t0, ncorr, nsamp);
}
