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

/* The host (qubic_cl/device.py) is the one source of the geometry constants:
 *   -DQCL_VW : samples per vector (must match the vector type above)
 *   -DQCL_NB : VW-sample vectors handled by one work-item of the projections */
#if !defined(QCL_VW) || !defined(QCL_NB)
#error "build with -DQCL_VW=<samples per vector> -DQCL_NB=<vectors per work-item>"
#endif
#if QCL_VW != VW
#error "QCL_VW does not match the vector width of this precision"
#endif
