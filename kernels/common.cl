/* Types shared by all qubic_cl kernels; precision and vector width chosen at build time.
 *   -DQCL_DOUBLE=1 : real = double (default: float)
 *   -DQCL_VW=<w>   : samples per vector, w in 1, 2, 4, 8, 16 (the host picks it from the
 *                    device: qubic_cl/device.py); w = 1 is scalar code (the GPU path)
 *   -DQCL_ACC_DOUBLE=1 : map accumulators of H^T in double (default when the device has fp64)
 * Vectors run over consecutive time samples of one detector (see shared/notes on PoCL).
 * Every operation on a vector acts lane by lane, so a sample's value does not depend on
 * the width. */
#if defined(QCL_DOUBLE) || defined(QCL_ACC_DOUBLE)
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#if !defined(QCL_VW) || !defined(QCL_NB)
#error "build with -DQCL_VW=<samples per vector> -DQCL_NB=<vectors per work-item>"
#endif
#if QCL_VW != 1 && QCL_VW != 2 && QCL_VW != 4 && QCL_VW != 8 && QCL_VW != 16
#error "QCL_VW must be 1, 2, 4, 8 or 16"
#endif
#define VW QCL_VW

#define QCL_CAT_(a, b) a##b
#define QCL_CAT(a, b) QCL_CAT_(a, b)

#ifdef QCL_DOUBLE
typedef double real;
typedef double4 real4;
#define QCL_REAL_NAME double
#else
typedef float real;
typedef float4 real4;
#define QCL_REAL_NAME float
#endif

#if VW == 1
/* scalar code: comparisons give 0 / 1 (not the all-ones lanes of vectors), so select()
 * and any() have their own forms (QCL_SELECT, qcl_any) */
typedef real realv;
typedef int intv;
#define vloadv(i, p) ((p)[(i)])
#define vstorev(v, i, p) ((p)[(i)] = (v))
#define convert_intv_rtz convert_int_rtz
#define convert_realv QCL_CAT(convert_, QCL_REAL_NAME)
#define IMASK(m) (m)
#define QCL_SELECT(a, b, c) ((c) ? (b) : (a))
#else
typedef QCL_CAT(QCL_REAL_NAME, VW) realv;
typedef QCL_CAT(int, VW) intv;
#define vloadv QCL_CAT(vload, VW)
#define vstorev QCL_CAT(vstore, VW)
#define convert_intv_rtz QCL_CAT(QCL_CAT(convert_int, VW), _rtz)
#define convert_realv QCL_CAT(QCL_CAT(convert_, QCL_REAL_NAME), VW)
#ifdef QCL_DOUBLE
/* comparisons of double vectors give long vectors; select() between int vectors needs
 * an int mask */
#define IMASK(m) QCL_CAT(convert_int, VW)(m)
#else
#define IMASK(m) (m)
#endif
#define QCL_SELECT(a, b, c) select((a), (b), (c))
#endif

#ifdef QCL_ACC_DOUBLE
typedef double acc_t;
typedef double4 acc4_t;
#else
typedef float acc_t;
typedef float4 acc4_t;
#endif

/* The helpers of the projections are always inlined (PoCL otherwise calls vec2pix as a
 * function): with no branch inside them either (healpix.cl), the blocks that the
 * projections evaluate together form one basic block, in which the compiler interleaves
 * their long dependency chains. */
#define QCL_INLINE inline __attribute__((always_inline))

/* x86 (AVX-512) gather intrinsics in the projections when the kernels are compiled for
 * an AVX-512 CPU (PoCL) at 16 floats or 8 doubles; -DQCL_NO_X86=1 forces the portable
 * code (tested). AVX2's gathers (8 floats) were 10% slower than the portable loads on an
 * AMD EPYC compiling for AVX2, and are not used. */
#if defined(__AVX512F__) && !defined(QCL_NO_X86) && \
    ((!defined(QCL_DOUBLE) && VW == 16) || (defined(QCL_DOUBLE) && VW == 8))
#define QCL_X86 1
#endif

/* a·b + c on vectors: fused (one rounding) in float32, where it is faster; in float64
 * the separate product and sum (FP_CONTRACT is off, see healpix.cl), so float64 keeps
 * the arithmetic of healpix_cxx. */
#ifdef QCL_DOUBLE
#define QCL_MAD(a, b, c) ((a) * (b) + (c))
#else
#define QCL_MAD(a, b, c) fma((realv)(a), (realv)(b), (realv)(c))
#endif

/* any() of a lane mask (the sign bits of intv; a scalar mask is 0 or 1) as a tree of ORs
 * ending in one test: PoCL compiles the built-in any() / all() on 16 lanes into a chain
 * of 8 extract-and-branch steps (replacing them: forward 1.02×, H^T 1.08×). */
QCL_INLINE int qcl_any(const intv m)
{
#if VW == 1
    return m != 0;
#else
#if VW == 16
    const int8 h8 = m.lo | m.hi;
#elif VW == 8
    const int8 h8 = m;
#endif
#if VW >= 8
    const int4 h4 = h8.lo | h8.hi;
#elif VW == 4
    const int4 h4 = m;
#endif
#if VW >= 4
    const int2 h2 = h4.lo | h4.hi;
#else
    const int2 h2 = m;
#endif
    return (h2.x | h2.y) < 0;
#endif
}

/* The host (qubic_cl/device.py) is the one source of the geometry constants:
 *   -DQCL_VW : samples per vector
 *   -DQCL_NB : VW-sample vectors handled by one work-item of the projections */
