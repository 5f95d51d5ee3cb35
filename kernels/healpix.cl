/* HEALPix RING vec2pix on vectors of directions, following healpix_cxx
 * T_Healpix_Base::vec2pix / loc2pix (the code path of healpy.vec2pix) operation by
 * operation, so that in double precision the pixels are those of healpy.
 * Requires nside a power of 2, 1 <= nside <= 8192 (int32 pixel indices). */
#pragma OPENCL FP_CONTRACT OFF

/* atan2(y, x) / (π/2), in [−2, 2]. In double precision fdlibm's atan (a reduction to
 * one of five intervals by its table of atan(0, 0.5, 1, 1.5, ∞), each in two parts, then
 * its degree-11 polynomial in the square) on |y/x|, the reduced argument formed from
 * |x|, |y| by one division, every interval evaluated and selected per lane (no branch),
 * then the quadrant as fdlibm's atan2 does: within 2 ulp of glibc's atan2 (healpy's),
 * the pixels those of healpy (tests/operators/test_healpix_kernel.py; 0 of 5.4e7
 * directions differed at nside 1-8192), and 1.2-1.3× faster for the whole float64
 * projection than PoCL's double atan2, which took ~55% of it. In single precision a
 * minimax odd polynomial of degree 15 on the octant ratio (max error 1e-7 in these
 * units, ~1 float32 ulp), about 30% faster for the whole projection than PoCL's atan2,
 * evaluated with fused multiply-adds. */
QCL_INLINE realv qcl_atan2_quarter(const realv y, const realv x)
{
#ifdef QCL_DOUBLE
    const realv ax = fabs(x), ay = fabs(y);
    /* interval k of r = |y/x|: [0, 7/16), [7/16, 11/16), [11/16, 19/16), [19/16, 39/16),
     * [39/16, ∞); the reduced argument t = num / den and atan(r) = atan(c_k) + atan(t) */
    const realv y16 = (real)16 * ay;
#define k1 (y16 >= (real)7 * ax)
#define k2 (y16 >= (real)11 * ax)
#define k3 (y16 >= (real)19 * ax)
#define k4 (y16 >= (real)39 * ax)
    realv num = ay, den = ax, hi = (realv)0, lo = (realv)0;
    num = QCL_SELECT(num, (real)2 * ay - ax, k1);
    den = QCL_SELECT(den, (real)2 * ax + ay, k1);
    hi = QCL_SELECT(hi, (realv)4.63647609000806093515e-01, k1);
    lo = QCL_SELECT(lo, (realv)2.26987774529616870924e-17, k1);
    num = QCL_SELECT(num, ay - ax, k2);
    den = QCL_SELECT(den, ay + ax, k2);
    hi = QCL_SELECT(hi, (realv)7.85398163397448278999e-01, k2);
    lo = QCL_SELECT(lo, (realv)3.06161699786838301793e-17, k2);
    num = QCL_SELECT(num, ay - (real)1.5 * ax, k3);
    den = QCL_SELECT(den, ax + (real)1.5 * ay, k3);
    hi = QCL_SELECT(hi, (realv)9.82793723247329054082e-01, k3);
    lo = QCL_SELECT(lo, (realv)1.39033110312309984516e-17, k3);
    num = QCL_SELECT(num, -ax, k4);
    den = QCL_SELECT(den, ay, k4);
    hi = QCL_SELECT(hi, (realv)1.57079632679489655800e+00, k4);
    lo = QCL_SELECT(lo, (realv)6.12323399573676603587e-17, k4);
#undef k1
#undef k2
#undef k3
#undef k4
    const realv t = num / den;
    const realv z = t * t, w = z * z;
    const realv s1 = z * ((real)3.33333333333329318027e-01 +
                     w * ((real)1.42857142725034663711e-01 +
                     w * ((real)9.09088713343650656196e-02 +
                     w * ((real)6.66107313738753120669e-02 +
                     w * ((real)4.97687799461593236017e-02 +
                     w * (real)1.62858201153657823623e-02)))));
    const realv s2 = w * ((real)-1.99999999998764832476e-01 +
                     w * ((real)-1.11111104054623557880e-01 +
                     w * ((real)-7.69187620504482999495e-02 +
                     w * ((real)-5.83357013379057348645e-02 +
                     w * (real)-3.65315727442169155270e-02))));
    realv a = hi - ((t * (s1 + s2) - lo) - t);
    /* x < 0: π − a, with π in two parts; y < 0: −a */
    a = QCL_SELECT(a, (real)3.1415926535897931160 - (a - (real)1.2246467991473531772e-16),
                   x < (real)0);
    a = QCL_SELECT(a, -a, y < (real)0);
    return a * (real)0.6366197723675813430755;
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
