/* The loop nest shared by every projection kernel (H and Hᵀ; one column, k columns,
 * repeated directions), written once as QCL_PEAK_LOOP, parameterised by what each kernel
 * does with the peaks' responses. */

/* Sample blocks evaluated together by the projections: QCL_IL independent vectors in one
 * basic block let the compiler interleave their long dependency chains (rotation, atan2,
 * pixel, gather); measured on PoCL/AVX-512, float32 forward, against one block at a
 * time: 2 blocks 1.2×, 4 blocks with the block loop unrolled 1.45× (8: no better). A
 * work-item of fewer blocks (the GPU path: one) takes them all at once. */
#if QCL_NB >= 4
#define QCL_IL 4
#else
#define QCL_IL QCL_NB
#endif
#if QCL_NB % QCL_IL
#error "QCL_NB must be a multiple of QCL_IL"
#endif

/* `#pragma unroll` for the loop that follows, in a form a macro (argument) can carry. */
#define QCL_UNROLL _Pragma("unroll")
/* No pragma: the loop that follows is unrolled, or not, as the compiler chooses. */
#define QCL_UNROLL_AUTO

/* Guards of QCL_PEAK_LOOP: skip the group of QCL_IL blocks from block b unless one of
 * them is live (bit b of `live`: block b has a non-zero sample); skip none. */
#define QCL_SKIP_DEAD_BLOCKS(live) if (!(((live) >> b) & ((1u << QCL_IL) - 1))) continue;
#define QCL_NO_SKIP

/* The arguments QCL_PEAK_ARGS (peaks.cl), passed on to a helper. */
#ifdef QCL_MIXING
#define QCL_MIX_PASS , mixing, nmix
#else
#define QCL_MIX_PASS
#endif
#define QCL_PEAK_PASS                                                                    \
    rot, nsamp_pad, det_n, ndet, weight, pk_start, pk_code, freq_par, freq_map, nfreq,   \
    kmax, cos_a, sin_a, nside, npix, pk_table QCL_MIX_PASS

/* Which maps sub-frequency j sees, and with which weight: the MAP argument of
 * QCL_PEAK_LOOP, QCL_MAP_OF_J(T, m, base, stride), and QCL_EACH_MAP(T, m, stride, V,
 * ...) around the body's gathers or scatters, the maps (or accumulators) of type T
 * `stride` reals apart from `base` (size_t).
 *   Default build (frequency map-making, FMM): sub-frequency j sees the single map
 *     m = base + freq_map[j]·stride, with the peak's own value: V = pk.val.
 *   -DQCL_MIXING=1 (component map-making, CMM): sub-frequency j sees Σ_c W[j, c] s_c, the
 *     nmix component maps s_c mixed by row j of W (`mixing`, (nfreq, nmix)); H being
 *     linear in the map, the statements run once per component c with W[j, c] != 0
 *     (a branch uniform over the work-item), m = base + c·stride and
 *     V = pk.val·W[j, c]: H gathers the components one after the other, Hᵀ scatters
 *     V·tod into each of them. For a one-hot W (W[j, c] = 1 if c = freq_map[j],
 *     else 0) this is the FMM's arithmetic in the FMM's order (pk.val·1 = pk.val): the
 *     same bits. */
#ifdef QCL_MIXING
#define QCL_MAP_OF_J(T, m, base, stride)                                                 \
    T m##_0 = (base);                                                                    \
    __global const real *restrict wj_ = mixing + (size_t)j * nmix
#define QCL_EACH_MAP(T, m, stride, V, ...)                                               \
    for (int c_ = 0; c_ < nmix; ++c_) {                                                  \
        const real w_ = wj_[c_];                                                         \
        if (w_ == (real)0) continue;                                                     \
        T m = m##_0 + (size_t)c_ * (stride);                                             \
        const real V = pk.val * w_;                                                      \
        __VA_ARGS__                                                                      \
    }
#else
#define QCL_MAP_OF_J(T, m, base, stride) T m = (base) + (size_t)freq_map[j] * (stride)
#define QCL_EACH_MAP(T, m, stride, V, ...)                                               \
    {                                                                                    \
        const real V = pk.val;                                                           \
        __VA_ARGS__                                                                      \
    }
#endif

/* The loop nest over the peaks of one work-item: detector d, QCL_NB blocks of VW
 * consecutive samples (or, in the repeat kernels, directions) from t0. In this order:
 *   for each sub-frequency j: MAP, the declaration of `m`, the map of sub-frequency j
 *       (the input maps of H, the accumulators of Hᵀ: map freq_map[j]; QCL_MAP_OF_J, with
 *       QCL_EACH_MAP in the body, for the mixing build too);
 *     for each kept peak p of (d, j): pk, the peak (its pk_table row);
 *       for each group of QCL_IL blocks, from block b (BLOCKS: QCL_UNROLL to unroll this
 *       loop, or QCL_UNROLL_AUTO):
 *         GUARD, a statement that skips (`continue`) a group that adds nothing (Hᵀ: the
 *             all-zero TOD of the padding: QCL_SKIP_DEAD_BLOCKS, or QCL_SKIP_DEAD_COLUMNS
 *             in projection_batch.cl), or QCL_NO_SKIP (H);
 *         r[u], u < QCL_IL: RESPOND(rot, nsamp_pad, t0 + (b + u)·VW, pk, nside) of type
 *             RESP_T (qcl_resp and qcl_respond_at; the repeat kernels qcl_dresp and
 *             qcl_respond_dir_at), the QCL_IL blocks in one basic block, each r[u].pix
 *             multiplied by PIXSTRIDE (k, the columns per pixel of batched input maps,
 *             for the batched H; 1 otherwise);
 *         the body (the remaining arguments): the gathers and sums (H) or the scatters
 *             (Hᵀ) of the group, reading r[u] and the peak's value (pk.val, or its
 *             weighted form from QCL_EACH_MAP).
 * Every kernel adds its samples' terms in this order of (j, p, b) (the columns of the
 * batched kernels are bit-identical to the single ones). */
#define QCL_PEAK_LOOP(d, t0, MAP, BLOCKS, GUARD, RESP_T, RESPOND, PIXSTRIDE, ...)        \
    for (int j = 0; j < nfreq; ++j) {                                                     \
        MAP;                                                                              \
        const int pstop = pk_start[(d) * nfreq + j + 1];                                  \
        for (int p = pk_start[(d) * nfreq + j]; p < pstop; ++p) {                         \
            const qcl_peak pk = qcl_load_peak(pk_table, p);                               \
            BLOCKS                                                                        \
            for (int b = 0; b < QCL_NB; b += QCL_IL) {                                    \
                GUARD                                                                     \
                RESP_T r[QCL_IL];                                                         \
                QCL_UNROLL                                                                \
                for (int u = 0; u < QCL_IL; ++u) {                                        \
                    r[u] = RESPOND(rot, nsamp_pad, (t0) + (b + u) * VW, pk, nside);       \
                    r[u].pix *= (PIXSTRIDE);                                              \
                }                                                                         \
                __VA_ARGS__                                                               \
            }                                                                             \
        }                                                                                 \
    }
