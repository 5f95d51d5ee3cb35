/* One synthesized-beam peak of the QUBIC acquisition operator H (spec 2.2-2.3, 3.1-3.2),
 * evaluated matrix-free: its time-independent part (the peak table, make_peaks) and its
 * response (pixel, polarization angle) at VW consecutive samples. The projections H and
 * Hᵀ (projection*.cl) and the preconditioner blocks (preconditioner.cl) are built on it.
 *
 * For detector d, time sample t, sub-frequency j and synthesized-beam peak p of the
 * detector's kept list, the kernels evaluate on the fly
 *   e_f   = (n_x - (λ_j/d_h) k_x, n_y - (λ_j/d_h) k_y, √(1 - ...))   peak direction, instrument
 *   val   = w_dj · exp(-θ_p² / (2σ_j²))                            primary beam × scalars
 *   e_g   = R_tᵀ e_f,  pix = vec2pix_ring(e_g)
 *   2ψ    from A = g·ê_φ^f, B = g·ê_θ^f with g = R_t ẑ (galactic pole in the instrument frame):
 *           cos 2ψ = (B² − A²)/(A² + B²), sin 2ψ = 2AB/(A² + B²)
 *         (from a = ê_θ^f·R_t ê_φ^g, b = −ê_φ^f·R_t ê_φ^g of spec 3.2; R_t has det −1 because
 *         the horizontal frame is left-handed, which flips the sign of both A and B and
 *         leaves 2ψ unchanged)
 *   d_dt += val [I + Q cos(2ψ + 4θ_hwp) + U sin(2ψ + 4θ_hwp)](pix)
 * w_dj holds ½ (polarizer) K_ν Δν A_ap T_inst D_d Ω_peak/Ω_pix N_h (host side, float64).
 *
 * The inputs QCL_PEAK_ARGS, common to both directions of every projection kernel and to
 * the preconditioner kernels (the maps and TOD layouts are in projection.cl):
 *   rot      (11, nsamp_pad)  rows R00 R01 R02 R10 R11 R12 R20 R21 R22 cos4θ sin4θ
 *   det_n    (ndet, 2)        n_x, n_y of n = −p/|p|
 *   weight   (ndet, nfreq)    w_dj
 *   pk_start (ndet·nfreq + 1) offsets into pk_code; pk_code = (k1 + kmax)(2kmax+1) + k2 + kmax
 *   freq_par (nfreq, 2)       λ_j/d_h, 1/(2σ_j²)
 *   freq_map (nfreq)          index of the input map seen by sub-frequency j
 *   pk_table (npeak, QCL_PK_STRIDE)  the time-independent part of each peak (make_peaks)
 * and, in the mixing build (-DQCL_MIXING=1, the projections of component map-making),
 *   mixing   (nfreq, nmix)    W[j, c], the weight of component map c seen by sub-frequency
 *                             j (replaces freq_map in the projections; projection_loop.cl)
 *   nmix                      the number of component maps
 */

#ifdef QCL_MIXING
#define QCL_MIX_ARGS , __global const real *restrict mixing, const int nmix
#else
#define QCL_MIX_ARGS
#endif

#define QCL_PEAK_ARGS                                                              \
    __global const real *restrict rot, const int nsamp_pad,                        \
    __global const real *restrict det_n, const int ndet,                           \
    __global const real *restrict weight,                                          \
    __global const int *restrict pk_start, __global const int *restrict pk_code,   \
    __global const real *restrict freq_par, __global const int *restrict freq_map, \
    const int nfreq, const int kmax, const real cos_a, const real sin_a,           \
    const int nside, const int npix, __global const real *restrict pk_table QCL_MIX_ARGS

/* Everything about one peak of one detector at one sub-frequency that does not depend
 * on time: its direction and local basis in the instrument frame and its value. */
typedef struct {
    real ex, ey, ez;        /* e_f */
    real thx, thy, thz;     /* ê_θ^f */
    real phx, phy;          /* ê_φ^f (z component 0) */
    real val;
} qcl_peak;

inline qcl_peak qcl_make_peak(const int code, const int kmax, const real cos_a,
                              const real sin_a, const real nx, const real ny,
                              const real lam, const real inv2s2, const real w)
{
    qcl_peak pk;
    const int nk = 2 * kmax + 1;
    const real k1 = (real)(code / nk - kmax);
    const real k2 = (real)(code % nk - kmax);
    const real kx = k1 * cos_a - k2 * sin_a;
    const real ky = k1 * sin_a + k2 * cos_a;
    pk.ex = nx - lam * kx;
    pk.ey = ny - lam * ky;
    const real s2 = pk.ex * pk.ex + pk.ey * pk.ey;
    const real s = sqrt(s2);
    pk.ez = sqrt((real)1 - s2);
    const real theta = asin(s);
    pk.val = w * exp(-theta * theta * inv2s2);
    const real cphi = s > (real)0 ? pk.ex / s : (real)1;
    const real sphi = s > (real)0 ? pk.ey / s : (real)0;
    pk.thx = cphi * pk.ez;
    pk.thy = sphi * pk.ez;
    pk.thz = -s;
    pk.phx = -sphi;
    pk.phy = cphi;
    return pk;
}

/* The time-independent part of every kept peak, computed once per acquisition by
 * make_peaks (qcl_make_peak on the device, so the same bits as computing it in the
 * projections) instead of once per peak and work-item (asin, exp, two square roots and
 * divisions: ~8% of the forward's profile): pk_table (npeak, QCL_PK_STRIDE) rows
 * ex ey ez thx thy thz phx phy val, indexed like pk_code. */
#define QCL_PK_STRIDE 12

__kernel void make_peaks(__global const real *restrict det_n, const int ndet,
                         __global const real *restrict weight,
                         __global const int *restrict pk_start,
                         __global const int *restrict pk_code,
                         __global const real *restrict freq_par, const int nfreq,
                         const int kmax, const real cos_a, const real sin_a,
                         __global real *restrict table)
{
    const int d = get_global_id(0);
    if (d >= ndet) return;
    const real nx = det_n[2 * d], ny = det_n[2 * d + 1];
    for (int j = 0; j < nfreq; ++j) {
        const real w = weight[d * nfreq + j];
        const real lam = freq_par[2 * j], inv2s2 = freq_par[2 * j + 1];
        const int pstop = pk_start[d * nfreq + j + 1];
        for (int p = pk_start[d * nfreq + j]; p < pstop; ++p) {
            const qcl_peak pk = qcl_make_peak(pk_code[p], kmax, cos_a, sin_a, nx, ny,
                                              lam, inv2s2, w);
            __global real *e = table + (size_t)QCL_PK_STRIDE * p;
            e[0] = pk.ex; e[1] = pk.ey; e[2] = pk.ez;
            e[3] = pk.thx; e[4] = pk.thy; e[5] = pk.thz;
            e[6] = pk.phx; e[7] = pk.phy; e[8] = pk.val;
            e[9] = 0; e[10] = 0; e[11] = 0;
        }
    }
}

QCL_INLINE qcl_peak qcl_load_peak(__global const real *restrict table, const int p)
{
    __global const real *e = table + (size_t)QCL_PK_STRIDE * p;
    qcl_peak pk;
    pk.ex = e[0]; pk.ey = e[1]; pk.ez = e[2];
    pk.thx = e[3]; pk.thy = e[4]; pk.thz = e[5];
    pk.phx = e[6]; pk.phy = e[7]; pk.val = e[8];
    return pk;
}

/* R_t and the HWP terms of VW consecutive samples. */
typedef struct {
    realv r00, r01, r02, r10, r11, r12, r20, r21, r22, c4, s4;
} qcl_rot;

QCL_INLINE qcl_rot qcl_load_rot(__global const real *restrict rot, const int nsamp_pad,
                                const int t0)
{
    qcl_rot R;
    R.r00 = vloadv(0, rot + 0 * nsamp_pad + t0);
    R.r01 = vloadv(0, rot + 1 * nsamp_pad + t0);
    R.r02 = vloadv(0, rot + 2 * nsamp_pad + t0);
    R.r10 = vloadv(0, rot + 3 * nsamp_pad + t0);
    R.r11 = vloadv(0, rot + 4 * nsamp_pad + t0);
    R.r12 = vloadv(0, rot + 5 * nsamp_pad + t0);
    R.r20 = vloadv(0, rot + 6 * nsamp_pad + t0);
    R.r21 = vloadv(0, rot + 7 * nsamp_pad + t0);
    R.r22 = vloadv(0, rot + 8 * nsamp_pad + t0);
    R.c4 = vloadv(0, rot + 9 * nsamp_pad + t0);
    R.s4 = vloadv(0, rot + 10 * nsamp_pad + t0);
    return R;
}

/* Pixel and HWP-rotated polarization response (cos, sin of 2ψ + 4θ_hwp) of one peak
 * for VW samples. float32 fuses the products and sums (QCL_MAD); float64 keeps the
 * separate products and sums of the earlier kernels, bit for bit. */
typedef struct {
    intv pix;
    realv cc, ss;
} qcl_resp;

/* The part of the response that does not depend on the HWP: pixel, cos 2ψ, sin 2ψ. */
typedef struct {
    intv pix;
    realv c2, s2;
} qcl_dresp;

QCL_INLINE qcl_dresp qcl_respond_dir(const realv r00, const realv r01, const realv r02,
                                     const realv r10, const realv r11, const realv r12,
                                     const realv r20, const realv r21, const realv r22,
                                     const qcl_peak pk, const int nside)
{
    qcl_dresp r;
    const realv xg = QCL_MAD(r20, pk.ez, QCL_MAD(r10, pk.ey, r00 * pk.ex));
    const realv yg = QCL_MAD(r21, pk.ez, QCL_MAD(r11, pk.ey, r01 * pk.ex));
    const realv zg = QCL_MAD(r22, pk.ez, QCL_MAD(r12, pk.ey, r02 * pk.ex));
    r.pix = qcl_vec2pix_ring_unit(nside, xg, yg, zg);
    const realv A = QCL_MAD(r12, pk.phy, r02 * pk.phx);
    const realv B = QCL_MAD(r22, pk.thz, QCL_MAD(r12, pk.thy, r02 * pk.thx));
    const realv n2 = QCL_MAD(B, B, A * A);
    const realv inv = QCL_SELECT((realv)0, (real)1 / n2, n2 > (real)0);
    r.c2 = QCL_SELECT((realv)1, QCL_MAD(B, B, -(A * A)) * inv, n2 > (real)0);
    r.s2 = (real)2 * A * B * inv;
    return r;
}

QCL_INLINE qcl_resp qcl_respond(const realv r00, const realv r01, const realv r02,
                                const realv r10, const realv r11, const realv r12,
                                const realv r20, const realv r21, const realv r22,
                                const realv c4, const realv s4, const qcl_peak pk,
                                const int nside)
{
    const qcl_dresp d = qcl_respond_dir(r00, r01, r02, r10, r11, r12, r20, r21, r22, pk,
                                        nside);
    qcl_resp r;
    r.pix = d.pix;
    r.cc = QCL_MAD(d.c2, c4, -(d.s2 * s4));
    r.ss = QCL_MAD(d.c2, s4, d.s2 * c4);
    return r;
}

QCL_INLINE qcl_resp qcl_respond_rot(const qcl_rot R, const qcl_peak pk, const int nside)
{
    return qcl_respond(R.r00, R.r01, R.r02, R.r10, R.r11, R.r12, R.r20, R.r21, R.r22,
                       R.c4, R.s4, pk, nside);
}

/* The response as named values pix, cc, ss, after QCL_LOAD_ROTATION (the form the
 * preconditioner kernels use). */
#define QCL_PEAK_SAMPLES(pk)                                                          \
    const qcl_resp qcl_resp_ = qcl_respond(r00, r01, r02, r10, r11, r12, r20, r21,   \
                                           r22, c4, s4, (pk), nside);                 \
    const intv pix = qcl_resp_.pix;                                                   \
    const realv cc = qcl_resp_.cc, ss = qcl_resp_.ss;

#define QCL_LOAD_ROTATION(t0)                                          \
    const realv r00 = vloadv(0, rot + 0 * nsamp_pad + (t0));           \
    const realv r01 = vloadv(0, rot + 1 * nsamp_pad + (t0));           \
    const realv r02 = vloadv(0, rot + 2 * nsamp_pad + (t0));           \
    const realv r10 = vloadv(0, rot + 3 * nsamp_pad + (t0));           \
    const realv r11 = vloadv(0, rot + 4 * nsamp_pad + (t0));           \
    const realv r12 = vloadv(0, rot + 5 * nsamp_pad + (t0));           \
    const realv r20 = vloadv(0, rot + 6 * nsamp_pad + (t0));           \
    const realv r21 = vloadv(0, rot + 7 * nsamp_pad + (t0));           \
    const realv r22 = vloadv(0, rot + 8 * nsamp_pad + (t0));           \
    const realv c4 = vloadv(0, rot + 9 * nsamp_pad + (t0));            \
    const realv s4 = vloadv(0, rot + 10 * nsamp_pad + (t0));

/* The response of VW samples from t: rotation and HWP loaded from rot (the form the
 * projections use). */
QCL_INLINE qcl_resp qcl_respond_at(__global const real *restrict rot, const int nsamp_pad,
                                   const int t, const qcl_peak pk, const int nside)
{
    return qcl_respond_rot(qcl_load_rot(rot, nsamp_pad, t), pk, nside);
}

/* The HWP-free part of the response of VW samples from i (the repeat projections). */
QCL_INLINE qcl_dresp qcl_respond_dir_at(__global const real *restrict rot,
                                        const int nsamp_pad, const int i,
                                        const qcl_peak pk, const int nside)
{
    const qcl_rot R = qcl_load_rot(rot, nsamp_pad, i);
    return qcl_respond_dir(R.r00, R.r01, R.r02, R.r10, R.r11, R.r12, R.r20, R.r21, R.r22,
                           pk, nside);
}
