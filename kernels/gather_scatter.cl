/* The memory side of the projections: the gathers of H (I, Q, U of VW pixels from the
 * interleaved maps (npix, 4)) and the scatters of Hᵀ (VW weighted (I, Q, U) added into
 * the acc_t accumulator maps, plain or by compare-and-swap atomics, pixel-major (npix, k,
 * 4) or, for the deterministic batched Hᵀ, column-major (npix, 3, kc)). With random
 * pointings the projections are bound by the latency of these accesses. */

/* Gather I, Q, U of VW pixels from a (npix, 4) map (`pix` in units of 4 reals).
 * AVX-512 (QCL_X86): three hardware gathers (1.3× the whole forward in float32, 1.2×
 * in float64), when the element offsets 4·pix fit their 32-bit lanes (`gather_ok`,
 * from the host's sizes); otherwise: float32 at 16 or 8 lanes, vector loads then
 * shuffles (8% faster on PoCL/AVX-512 than going through private arrays, which costs
 * store-forwarding stalls); float64 and other widths, through private arrays; one
 * sample (VW = 1, the GPU path), one 4-wide load. The values are the same bits either
 * way. */
/* g<l> = the (I, Q, U, 0) of lane l's pixel */
#define QCL_G4(l, m, pix) const real4 g##l = vload4((pix).s##l, (m));
#if VW == 1
#define QCL_GATHER_IQU_PORTABLE(m, pix, I, Q, U)                              \
    {                                                                         \
        const real4 v_ = vload4((pix), (m));                                  \
        I = v_.x; Q = v_.y; U = v_.z;                                         \
    }
#elif !defined(QCL_DOUBLE) && VW == 16
#define QCL_GATHER_IQU_PORTABLE(m, pix, I, Q, U)                                         \
    {                                                                                    \
        QCL_G4(0, m, pix) QCL_G4(1, m, pix) QCL_G4(2, m, pix) QCL_G4(3, m, pix)          \
        QCL_G4(4, m, pix) QCL_G4(5, m, pix) QCL_G4(6, m, pix) QCL_G4(7, m, pix)          \
        QCL_G4(8, m, pix) QCL_G4(9, m, pix) QCL_G4(a, m, pix) QCL_G4(b, m, pix)          \
        QCL_G4(c, m, pix) QCL_G4(d, m, pix) QCL_G4(e, m, pix) QCL_G4(f, m, pix)          \
        I = (realv)(g0.x, g1.x, g2.x, g3.x, g4.x, g5.x, g6.x, g7.x,                      \
                    g8.x, g9.x, ga.x, gb.x, gc.x, gd.x, ge.x, gf.x);                     \
        Q = (realv)(g0.y, g1.y, g2.y, g3.y, g4.y, g5.y, g6.y, g7.y,                      \
                    g8.y, g9.y, ga.y, gb.y, gc.y, gd.y, ge.y, gf.y);                     \
        U = (realv)(g0.z, g1.z, g2.z, g3.z, g4.z, g5.z, g6.z, g7.z,                      \
                    g8.z, g9.z, ga.z, gb.z, gc.z, gd.z, ge.z, gf.z);                     \
    }
#elif !defined(QCL_DOUBLE) && VW == 8
#define QCL_GATHER_IQU_PORTABLE(m, pix, I, Q, U)                                         \
    {                                                                                    \
        QCL_G4(0, m, pix) QCL_G4(1, m, pix) QCL_G4(2, m, pix) QCL_G4(3, m, pix)          \
        QCL_G4(4, m, pix) QCL_G4(5, m, pix) QCL_G4(6, m, pix) QCL_G4(7, m, pix)          \
        I = (realv)(g0.x, g1.x, g2.x, g3.x, g4.x, g5.x, g6.x, g7.x);                     \
        Q = (realv)(g0.y, g1.y, g2.y, g3.y, g4.y, g5.y, g6.y, g7.y);                     \
        U = (realv)(g0.z, g1.z, g2.z, g3.z, g4.z, g5.z, g6.z, g7.z);                     \
    }
#else
#define QCL_GATHER_IQU_PORTABLE(m, pix, I, Q, U)                              \
    {                                                                         \
        int pa_[VW];                                                          \
        real i_[VW], q_[VW], u_[VW];                                          \
        vstorev(pix, 0, pa_);                                                 \
        for (int l_ = 0; l_ < VW; ++l_) {                                     \
            const real4 v_ = vload4(pa_[l_], m);                              \
            i_[l_] = v_.x; q_[l_] = v_.y; u_[l_] = v_.z;                      \
        }                                                                     \
        I = vloadv(0, i_); Q = vloadv(0, q_); U = vloadv(0, u_);              \
    }
#endif

#ifdef QCL_X86
#ifdef QCL_DOUBLE
#define QCL_GATHER1(m, i4) __builtin_ia32_gathersiv8df((realv)0, (m), (i4), (uchar)0xff, 8)
#else
#define QCL_GATHER1(m, i4) __builtin_ia32_gathersiv16sf((realv)0, (m), (i4), (ushort)0xffff, 4)
#endif
#define QCL_GATHER_IQU(m, pix, I, Q, U, gather_ok)                            \
    if (gather_ok) {                                                          \
        const intv i4_ = (pix) * 4;                                           \
        I = QCL_GATHER1((m), i4_);                                            \
        Q = QCL_GATHER1((m) + 1, i4_);                                        \
        U = QCL_GATHER1((m) + 2, i4_);                                        \
    } else QCL_GATHER_IQU_PORTABLE(m, pix, I, Q, U)
#else
#define QCL_GATHER_IQU(m, pix, I, Q, U, gather_ok) QCL_GATHER_IQU_PORTABLE(m, pix, I, Q, U)
#endif

/* out + val (I + Q cc + U ss), the forward's sum over peaks (fused in float32). */
#define QCL_FORWARD_TERM(out, val, I, Q, U, r) \
    QCL_MAD((val), QCL_MAD((U), (r).ss, QCL_MAD((Q), (r).cc, (I))), (out))

/* Compare-and-swap float addition (the atomic Hᵀ; not bit-reproducible). */
#ifdef QCL_ACC_DOUBLE
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
inline void qcl_atomic_add(volatile __global acc_t *p, const acc_t v)
{
    union { acc_t f; long i; } old, new_;
    do {
        old.f = *p;
        new_.f = old.f + v;
    } while (atom_cmpxchg((volatile __global long *)p, old.i, new_.i) != old.i);
}
#else
inline void qcl_atomic_add(volatile __global acc_t *p, const acc_t v)
{
    union { acc_t f; int i; } old, new_;
    do {
        old.f = *p;
        new_.f = old.f + v;
    } while (atomic_cmpxchg((volatile __global int *)p, old.i, new_.i) != old.i);
}
#endif

#ifdef QCL_ACC_DOUBLE
typedef double8 acc8_t;
#define convert_acc8 convert_double8
#define QCL_ACC_NAME double
#else
typedef float8 acc8_t;
#define convert_acc8 convert_float8
#define QCL_ACC_NAME float
#endif
#if VW > 1
/* the accumulator type with VW lanes */
typedef QCL_CAT(QCL_ACC_NAME, VW) accv_t;
#define convert_accv QCL_CAT(QCL_CAT(convert_, QCL_ACC_NAME), VW)
#endif

/* m[(pix - pix0)·kc + c] += (wt, wq, wu, 0) for the VW lanes in order (acc4_t entries),
 * the H^T scatter. With every lane inside the window and no atomics: the lanes are
 * converted to acc_t as whole vectors and added by an unrolled sequence of vector
 * read-modify-writes (no per-lane branch); the lanes' offsets reach the integer
 * registers through memory (a volatile copy, then scalar loads) rather than by vector
 * extracts, which would compete with the transposing shuffles for the shuffle port (H^T
 * 1.09× faster). Otherwise lane by lane. The same sums in the same order either way. */
#define QCL_ACC1(L, O, I8, Q8, U8)                                                  \
    {                                                                               \
        __global acc_t *mp_ = m + 4 * ((size_t)ka_[(O) + 0x##L] * kc + c);          \
        vstore4(vload4(0, mp_) + (acc4_t)((I8).s##L, (Q8).s##L, (U8).s##L, 0), 0, mp_); \
    }
#define QCL_ACC2(O, I8, Q8, U8) QCL_ACC1(0, O, I8, Q8, U8) QCL_ACC1(1, O, I8, Q8, U8)
#define QCL_ACC4(O, I8, Q8, U8)                                                     \
    QCL_ACC2(O, I8, Q8, U8) QCL_ACC1(2, O, I8, Q8, U8) QCL_ACC1(3, O, I8, Q8, U8)
#define QCL_ACC8(O, I8, Q8, U8)                                                     \
    QCL_ACC4(O, I8, Q8, U8)                                                         \
    QCL_ACC1(4, O, I8, Q8, U8) QCL_ACC1(5, O, I8, Q8, U8)                          \
    QCL_ACC1(6, O, I8, Q8, U8) QCL_ACC1(7, O, I8, Q8, U8)
#define QCL_ACC16(O, I8, Q8, U8)                                                    \
    QCL_ACC8(O, I8, Q8, U8)                                                         \
    QCL_ACC1(8, O, I8, Q8, U8) QCL_ACC1(9, O, I8, Q8, U8)                          \
    QCL_ACC1(a, O, I8, Q8, U8) QCL_ACC1(b, O, I8, Q8, U8)                          \
    QCL_ACC1(c, O, I8, Q8, U8) QCL_ACC1(d, O, I8, Q8, U8)                          \
    QCL_ACC1(e, O, I8, Q8, U8) QCL_ACC1(f, O, I8, Q8, U8)
#define QCL_ACCV QCL_CAT(QCL_ACC, VW)

QCL_INLINE void qcl_scatter_iqu(__global acc_t *restrict m, const int kc, const int c,
                                const intv pix, const int pix0, const int npix_acc,
                                const realv wt, const realv wq, const realv wu,
                                const int atomic)
{
    const intv k = pix - pix0;
#if VW == 1
    if (!atomic && k >= 0 && k < npix_acc) {
        __global acc_t *mp = m + 4 * ((size_t)k * kc + c);
        vstore4(vload4(0, mp) + (acc4_t)(wt, wq, wu, 0), 0, mp);
        return;
    }
#else
    if (!atomic && !qcl_any((k < 0) | (k >= npix_acc))) {
        __attribute__((aligned(4 * VW))) volatile int ka_[VW];
        *((volatile intv *)ka_) = k;
#if VW == 16 && !defined(QCL_DOUBLE) && defined(QCL_ACC_DOUBLE)
        /* float32 into double accumulators: two halves of 8 lanes */
        const acc8_t i0 = convert_acc8(wt.lo), q0 = convert_acc8(wq.lo),
                     u0 = convert_acc8(wu.lo);
        const acc8_t i1 = convert_acc8(wt.hi), q1 = convert_acc8(wq.hi),
                     u1 = convert_acc8(wu.hi);
        QCL_ACC8(0, i0, q0, u0)
        QCL_ACC8(8, i1, q1, u1)
#else
        const accv_t i0 = convert_accv(wt), q0 = convert_accv(wq), u0 = convert_accv(wu);
        QCL_ACCV(0, i0, q0, u0)
#endif
        return;
    }
#endif
    int pa[VW];
    real iv[VW], qv[VW], uv[VW];
    vstorev(pix, 0, pa);
    vstorev(wt, 0, iv);
    vstorev(wq, 0, qv);
    vstorev(wu, 0, uv);
    for (int l = 0; l < VW; ++l) {
        const unsigned int ip = (unsigned int)(pa[l] - pix0);
        if (ip >= (unsigned int)npix_acc) continue;   /* cannot happen: guard */
        __global acc_t *mp = m + 4 * ((size_t)ip * kc + c);
        if (atomic) {
            qcl_atomic_add(mp, iv[l]);
            qcl_atomic_add(mp + 1, qv[l]);
            qcl_atomic_add(mp + 2, uv[l]);
        } else {
            vstore4(vload4(0, mp) + (acc4_t)(iv[l], qv[l], uv[l], 0), 0, mp);
        }
    }
}

/* The column-major scatter of the deterministic batched Hᵀ (projection_batch.cl): the
 * accumulators are (npix_acc, 3, kc) per map, the kc I of a pixel contiguous, then its kc
 * Q, then its kc U, and the TOD of the ng columns of a sample are contiguous in a private
 * tile (QCL_KT reals per sample). Each lane (one sample, one pixel) adds val·t·(1, cos,
 * sin) of all the columns with three vector read-modify-writes per 8 (then 4, 2, 1)
 * columns, where the pixel-major layout took one scalar extraction and one 4-wide
 * read-modify-write per column (float32, 220 GHz, 992 × 1000 random pointings, nside
 * 256, quiet 2 cores: k = 16 H^T 6.3-6.5 s → 2.8-3.0 s, k = 8 3.1 → 1.6 s). The sums per
 * (pixel, column) are those of qcl_scatter_iqu: the same products in the same precision,
 * lanes in order. */
#define QCL_KT 16

#ifdef QCL_DOUBLE
typedef double8 real8;
typedef double2 real2;
#else
typedef float8 real8;
typedef float2 real2;
#endif
#ifdef QCL_ACC_DOUBLE
#define convert_acc4 convert_double4
#define convert_acc2 convert_double2
#else
#define convert_acc4 convert_float4
#define convert_acc2 convert_float2
#endif

QCL_INLINE void qcl_scatter_cols(__global acc_t *restrict m, const int kc, const int ng,
                                 const intv pix, const int pix0, const int npix_acc,
                                 const real val, const realv cc, const realv ss,
                                 const real *restrict tile)
{
    int pa[VW];
    real cv[VW], sv[VW];
    vstorev(pix, 0, pa);
    vstorev(cc, 0, cv);
    vstorev(ss, 0, sv);
    for (int l = 0; l < VW; ++l) {
        const unsigned int ip = (unsigned int)(pa[l] - pix0);
        if (ip >= (unsigned int)npix_acc) continue;   /* cannot happen: guard */
        __global acc_t *mi = m + (size_t)ip * 3 * kc;
        __global acc_t *mq = mi + kc, *mu = mq + kc;
        const real *tl = tile + l * QCL_KT;
        const real c = cv[l], s = sv[l];
        int j = 0;
        for (; j + 8 <= ng; j += 8) {
            const real8 wt = val * vload8(0, tl + j);
            vstore8(vload8(0, mi + j) + convert_acc8(wt), 0, mi + j);
            vstore8(vload8(0, mq + j) + convert_acc8(wt * c), 0, mq + j);
            vstore8(vload8(0, mu + j) + convert_acc8(wt * s), 0, mu + j);
        }
        if (j + 4 <= ng) {
            const real4 wt = val * vload4(0, tl + j);
            vstore4(vload4(0, mi + j) + convert_acc4(wt), 0, mi + j);
            vstore4(vload4(0, mq + j) + convert_acc4(wt * c), 0, mq + j);
            vstore4(vload4(0, mu + j) + convert_acc4(wt * s), 0, mu + j);
            j += 4;
        }
        if (j + 2 <= ng) {
            const real2 wt = val * vload2(0, tl + j);
            vstore2(vload2(0, mi + j) + convert_acc2(wt), 0, mi + j);
            vstore2(vload2(0, mq + j) + convert_acc2(wt * c), 0, mq + j);
            vstore2(vload2(0, mu + j) + convert_acc2(wt * s), 0, mu + j);
            j += 2;
        }
        for (; j < ng; ++j) {
            const real wt = val * tl[j];
            mi[j] += (acc_t)wt;
            mq[j] += (acc_t)(wt * c);
            mu[j] += (acc_t)(wt * s);
        }
    }
}

