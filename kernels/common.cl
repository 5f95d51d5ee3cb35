/* Types shared by all qubic_cl kernels; precision chosen at build time.
 *   -DQCL_DOUBLE=1 : real = double, vectors of 8 samples
 *   (default)      : real = float,  vectors of 16 samples
 *   -DQCL_ACC_DOUBLE=1 : map accumulators of H^T in double (default when the device has fp64)
 * Vectors run over consecutive time samples of one detector (see shared/notes on PoCL). */
#if defined(QCL_DOUBLE) || defined(QCL_ACC_DOUBLE)
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#ifdef QCL_DOUBLE
typedef double real;
typedef double4 real4;
typedef double8 realv;
typedef int8 intv;
#define VW 8
#define vloadv vload8
#define vstorev vstore8
#define convert_intv_rtz convert_int8_rtz
#define convert_realv convert_double8
/* comparisons of double8 give long8; select() between int8 needs an int8 mask */
#define IMASK(m) convert_int8(m)
#else
typedef float real;
typedef float4 real4;
typedef float16 realv;
typedef int16 intv;
#define VW 16
#define vloadv vload16
#define vstorev vstore16
#define convert_intv_rtz convert_int16_rtz
#define convert_realv convert_float16
#define IMASK(m) (m)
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

/* x86 (AVX-512) intrinsics: hardware gathers in the projections when the kernels are
 * compiled for an AVX-512 CPU (PoCL); -DQCL_NO_X86=1 forces the portable code (tested). */
#if defined(__AVX512F__) && !defined(QCL_NO_X86)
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

/* any() of a lane mask (the sign bits of intv) as a tree of ORs ending in one test: PoCL
 * compiles the built-in any() / all() on 16 lanes into a chain of 8 extract-and-branch
 * steps (replacing them: forward 1.02×, H^T 1.08×). */
QCL_INLINE int qcl_any(const intv m)
{
#ifdef QCL_DOUBLE
    const int4 a = m.lo | m.hi;
#else
    const int8 h = m.lo | m.hi;
    const int4 a = h.lo | h.hi;
#endif
    const int2 b = a.lo | a.hi;
    return (b.x | b.y) < 0;
}

/* The host (qubic_cl/device.py) is the one source of the geometry constants:
 *   -DQCL_VW : samples per vector (must match the vector type above)
 *   -DQCL_NB : VW-sample vectors handled by one work-item of the projections */
#if !defined(QCL_VW) || !defined(QCL_NB)
#error "build with -DQCL_VW=<samples per vector> -DQCL_NB=<vectors per work-item>"
#endif
#if QCL_VW != VW
#error "QCL_VW does not match the vector width of this precision"
#endif
