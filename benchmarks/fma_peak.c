/* Peak fp32 multiply-add throughput of one core: CHAINS independent accumulator chains of
 * acc = acc * a + b, each a full vector register wide, so that the FMA units are never
 * waiting on a previous result (CHAINS >= FMA latency x FMA units per core).
 *
 * benchmarks/population_speed.py compiles this file once per ISA variant the CPU runs,
 * with the system C compiler, and calls fma_peak() through ctypes:
 *
 *   avx512    -O2 -mavx512f -mfma   16-wide zmm, 24 chains  (_mm512_fmadd_ps)
 *   avx2      -O2 -mavx2 -mfma       8-wide ymm, 12 chains  (_mm256_fmadd_ps)
 *   portable  -O2                   plain C over an array of 8 x 12 floats, whatever the
 *                                   compiler makes of it without -m flags (SSE2 mul + add
 *                                   on x86-64, NEON on aarch64)
 *
 * One iteration does CHAINS x LANES multiply-adds = 2 x CHAINS x LANES FLOPs; fma_lanes()
 * and fma_chains() report the two numbers the caller multiplies by. The chains converge
 * to b / (1 - a) (a just below 1), so no value overflows or turns denormal however long
 * it runs. It is not in strategies/accel/src: it is a measuring stick, not a kernel.
 */

#include <stddef.h>

#if defined(__AVX512F__) && defined(__FMA__)
#include <immintrin.h>
#define LANES 16
#define CHAINS 24
#define VARIANT "avx512"
#elif defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define LANES 8
#define CHAINS 12
#define VARIANT "avx2"
#else
#define LANES 8
#define CHAINS 12
#define VARIANT "portable"
#endif

int fma_lanes(void) { return LANES; }
int fma_chains(void) { return CHAINS; }
const char *fma_variant(void) { return VARIANT; }

/* Runs `iters` iterations; returns the sum of every accumulator (so the work is kept). */
double fma_peak(long iters, float a, float b) {
    double total = 0.0;
#if defined(__AVX512F__) && defined(__FMA__)
    __m512 va = _mm512_set1_ps(a), vb = _mm512_set1_ps(b);
    __m512 acc[CHAINS];
    for (int k = 0; k < CHAINS; k++) acc[k] = _mm512_set1_ps((float)k * 1e-3f);
    for (long i = 0; i < iters; i++) {
        /* written out: the compiler keeps all 24 accumulators in zmm registers */
        acc[0] = _mm512_fmadd_ps(acc[0], va, vb);   acc[1] = _mm512_fmadd_ps(acc[1], va, vb);
        acc[2] = _mm512_fmadd_ps(acc[2], va, vb);   acc[3] = _mm512_fmadd_ps(acc[3], va, vb);
        acc[4] = _mm512_fmadd_ps(acc[4], va, vb);   acc[5] = _mm512_fmadd_ps(acc[5], va, vb);
        acc[6] = _mm512_fmadd_ps(acc[6], va, vb);   acc[7] = _mm512_fmadd_ps(acc[7], va, vb);
        acc[8] = _mm512_fmadd_ps(acc[8], va, vb);   acc[9] = _mm512_fmadd_ps(acc[9], va, vb);
        acc[10] = _mm512_fmadd_ps(acc[10], va, vb); acc[11] = _mm512_fmadd_ps(acc[11], va, vb);
        acc[12] = _mm512_fmadd_ps(acc[12], va, vb); acc[13] = _mm512_fmadd_ps(acc[13], va, vb);
        acc[14] = _mm512_fmadd_ps(acc[14], va, vb); acc[15] = _mm512_fmadd_ps(acc[15], va, vb);
        acc[16] = _mm512_fmadd_ps(acc[16], va, vb); acc[17] = _mm512_fmadd_ps(acc[17], va, vb);
        acc[18] = _mm512_fmadd_ps(acc[18], va, vb); acc[19] = _mm512_fmadd_ps(acc[19], va, vb);
        acc[20] = _mm512_fmadd_ps(acc[20], va, vb); acc[21] = _mm512_fmadd_ps(acc[21], va, vb);
        acc[22] = _mm512_fmadd_ps(acc[22], va, vb); acc[23] = _mm512_fmadd_ps(acc[23], va, vb);
    }
    for (int k = 0; k < CHAINS; k++) total += (double)_mm512_reduce_add_ps(acc[k]);
#elif defined(__AVX2__) && defined(__FMA__)
    __m256 va = _mm256_set1_ps(a), vb = _mm256_set1_ps(b);
    __m256 acc[CHAINS];
    for (int k = 0; k < CHAINS; k++) acc[k] = _mm256_set1_ps((float)k * 1e-3f);
    for (long i = 0; i < iters; i++) {
        acc[0] = _mm256_fmadd_ps(acc[0], va, vb);   acc[1] = _mm256_fmadd_ps(acc[1], va, vb);
        acc[2] = _mm256_fmadd_ps(acc[2], va, vb);   acc[3] = _mm256_fmadd_ps(acc[3], va, vb);
        acc[4] = _mm256_fmadd_ps(acc[4], va, vb);   acc[5] = _mm256_fmadd_ps(acc[5], va, vb);
        acc[6] = _mm256_fmadd_ps(acc[6], va, vb);   acc[7] = _mm256_fmadd_ps(acc[7], va, vb);
        acc[8] = _mm256_fmadd_ps(acc[8], va, vb);   acc[9] = _mm256_fmadd_ps(acc[9], va, vb);
        acc[10] = _mm256_fmadd_ps(acc[10], va, vb); acc[11] = _mm256_fmadd_ps(acc[11], va, vb);
    }
    for (int k = 0; k < CHAINS; k++) {
        float lanes[LANES];
        _mm256_storeu_ps(lanes, acc[k]);
        for (int j = 0; j < LANES; j++) total += (double)lanes[j];
    }
#else
    float acc[CHAINS * LANES];
    for (int k = 0; k < CHAINS * LANES; k++) acc[k] = (float)k * 1e-3f;
    for (long i = 0; i < iters; i++)
        for (int k = 0; k < CHAINS * LANES; k++) acc[k] = acc[k] * a + b;
    for (int k = 0; k < CHAINS * LANES; k++) total += (double)acc[k];
#endif
    return total;
}
