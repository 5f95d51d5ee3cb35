/* HEALPix RING vec2pix on vectors of directions, following healpix_cxx
 * T_Healpix_Base::vec2pix / loc2pix (the code path of healpy.vec2pix) operation by
 * operation, so that in double precision the pixels are those of healpy.
 * Requires nside a power of 2, 1 <= nside <= 8192 (int32 pixel indices). */
#pragma OPENCL FP_CONTRACT OFF

/* atan2(y, x) / (π/2), in [−2, 2]. In double precision the library atan2 (pixels
 * identical to healpy); in single precision a minimax odd polynomial of degree 15 on
 * the octant ratio (max error 1e-7 in these units, ~1 float32 ulp), about 30% faster
 * for the whole projection than PoCL's atan2, evaluated with fused multiply-adds. */
QCL_INLINE realv qcl_atan2_quarter(const realv y, const realv x)
{
#ifdef QCL_DOUBLE
    return atan2(y, x) * (real)0.6366197723675813430755;
#else
    const realv ax = fabs(x), ay = fabs(y);
    const realv t = fmin(ax, ay) / fmax(ax, ay);
    const realv u = t * t;
    realv p = (realv)-0.00258115f;
    p = QCL_MAD(p, u, 0.01391809f);
    p = QCL_MAD(p, u, -0.03559438f);
    p = QCL_MAD(p, u, 0.06138369f);
    p = QCL_MAD(p, u, -0.08854487f);
    p = QCL_MAD(p, u, 0.12698373f);
    p = QCL_MAD(p, u, -0.21218448f);
    p = QCL_MAD(p, u, 0.63661935f);
    p *= t;
    p = QCL_SELECT(p, 1.0f - p, ay > ax);
    p = QCL_SELECT(p, 2.0f - p, x < 0.0f);
    return QCL_SELECT(p, -p, y < 0.0f);
#endif
}

/* Pixel of the direction (x, y, z)·xl, with xl = 1/|v| (1 for unit vectors). The
 * equatorial belt and the polar caps are both evaluated for every vector and selected
 * per lane (no branch: vectors of a patch often straddle |z| = 2/3, and one basic
 * block lets the compiler interleave independent vectors); the costly |z| > 0.99
 * refinement (two square roots and a division) only when a lane needs it. */
QCL_INLINE intv qcl_vec2pix_ring_scaled(const int nside, const realv x, const realv y,
                                        const realv z, const realv xl)
{
    const realv nz = z * xl;
    const realv za = fabs(nz);
    /* tt = fmodulo(phi / (pi/2), 4) in [0, 4); safe_atan2: phi = 0 when x = y = 0 */
    realv tt = qcl_atan2_quarter(y, x);
    tt = QCL_SELECT(tt, (realv)0, (x == (real)0) & (y == (real)0));
    tt = QCL_SELECT(tt, tt + (real)4, tt < (real)0);
    tt = QCL_SELECT(tt, (realv)0, tt >= (real)4);

    const int nl4 = 4 * nside;
    const real rn = (real)nside;
    const intv eq = IMASK(za <= (real)(2.0 / 3.0));
    intv pix;

    {   /* equatorial region |z| <= 2/3 */
        const int ncap = 2 * nside * (nside - 1);
        const realv temp1 = rn * ((real)0.5 + tt);
        const realv temp2 = rn * nz * (real)0.75;
        const intv jp = convert_intv_rtz(temp1 - temp2);
        const intv jm = convert_intv_rtz(temp1 + temp2);
        const intv ir = nside + 1 + jp - jm;
        const intv kshift = 1 - (ir & 1);
        const intv t1 = jp + jm - nside + kshift + 1 + nl4 + nl4;
        const intv ip = (t1 >> 1) & (nl4 - 1);
        pix = ncap + (ir - 1) * nl4 + ip;
    }
    {   /* polar caps */
        const int npix = 12 * nside * nside;
        const realv tp = tt - floor(tt);
        realv tmp = rn * sqrt((real)3 * ((real)1 - za));
        if (qcl_any(IMASK(za > (real)0.99))) {
            const realv sth = sqrt(x * x + y * y) * xl;
            tmp = QCL_SELECT(tmp, rn * sth / sqrt(((real)1 + za) / (real)3), za > (real)0.99);
        }
        const intv jp2 = convert_intv_rtz(tp * tmp);
        const intv jm2 = convert_intv_rtz(((real)1 - tp) * tmp);
        const intv ir2 = jp2 + jm2 + 1;
        intv ip2 = convert_intv_rtz(tt * convert_realv(ir2));
        ip2 = QCL_SELECT(ip2, ip2 - 4 * ir2, ip2 >= 4 * ir2);
        const intv pix_n = 2 * ir2 * (ir2 - 1) + ip2;
        const intv pix_s = npix - 2 * ir2 * (ir2 + 1) + ip2;
        pix = QCL_SELECT(QCL_SELECT(pix_s, pix_n, IMASK(nz > (real)0)), pix, eq);
    }
    return pix;
}

/* healpy.vec2pix semantics for any non-zero vector. */
QCL_INLINE intv qcl_vec2pix_ring(const int nside, const realv x, const realv y, const realv z)
{
    return qcl_vec2pix_ring_scaled(nside, x, y, z, (real)1 / sqrt(x * x + y * y + z * z));
}

/* For unit vectors (rotated peak directions): no normalisation. */
QCL_INLINE intv qcl_vec2pix_ring_unit(const int nside, const realv x, const realv y,
                                      const realv z)
{
    return qcl_vec2pix_ring_scaled(nside, x, y, z, (realv)1);
}

/* Test entry points: pixels of n directions (n a multiple of VW), vec (3, n). */
__kernel void vec2pix_ring_unit(const int nside, __global const real *restrict vec,
                                __global int *restrict pix)
{
    const int i = get_global_id(0) * VW;
    const int n = get_global_size(0) * VW;
    const intv p = qcl_vec2pix_ring_unit(nside, vloadv(0, vec + i), vloadv(0, vec + n + i),
                                         vloadv(0, vec + 2 * n + i));
    vstorev(p, 0, pix + i);
}

__kernel void vec2pix_ring(const int nside, __global const real *restrict vec,
                           __global int *restrict pix)
{
    const int i = get_global_id(0) * VW;
    const realv x = vloadv(0, vec + i);
    const realv y = vloadv(0, vec + get_global_size(0) * VW + i);
    const realv z = vloadv(0, vec + 2 * get_global_size(0) * VW + i);
    const intv p = qcl_vec2pix_ring(nside, x, y, z);
    vstorev(p, 0, pix + i);
}
