/* Training-mode BatchNorm followed by SiLU on bfloat16 channels-last tensors, forward and backward in
 * one kernel each (AVX-512 with AVX512_BF16), for activescrew's CPU trainer.
 *
 * Why: PyTorch runs BatchNorm and SiLU as separate passes over memory (forward: statistics, normalise,
 * SiLU; backward: SiLU gradient, BatchNorm reduction, BatchNorm input gradient), about 45 % of a
 * YOLOX-nano bf16 training step on the CPU. Here the forward reads x twice and writes z once, and the
 * backward reads x and the output gradient twice and writes the input gradient once, recomputing the
 * BatchNorm output instead of storing it.
 *
 * Layout: x is [rows, C] with rows = N*H*W (channels last). Statistics accumulate in float32 over tiles
 * of 64 rows and in double across tiles and threads (in thread order, so runs repeat exactly), on values shifted by the first row (no cancellation when the
 * mean is large against the spread). All arithmetic is float32; results are rounded to bfloat16 to
 * nearest even. The BatchNorm output is rounded to bf16 before SiLU, and the SiLU gradient before the
 * BatchNorm backward, at the same two points as PyTorch's bf16 ops: without those two roundings the
 * kernel was closer to float64 per call, yet the network's gradients were unstable (norms up to 10x
 * float32's on some batches) and the trained models evaluated worse (docs/detector.md, Runtime).
 *
 * Built at run time by activescrew.detection.models.fused_bn_silu with -march=native; the Python side
 * checks the CPU flags first, so the #error only fires when the compiler disagrees.
 */
#include "bf16_avx512.h"

#include <math.h>
#include <omp.h>
#include <stdlib.h>
#include <string.h>

#define TILE_ROWS 64

/* e^x, relative error about 2e-7 for |x| <= 88 (clamped outside; SiLU saturates long before). */
static inline __m512 exp_ps(__m512 x) {
  x = _mm512_max_ps(_mm512_min_ps(x, _mm512_set1_ps(88.0f)), _mm512_set1_ps(-88.0f));
  __m512 t = _mm512_mul_ps(x, _mm512_set1_ps(1.44269504f));
  __m512 n = _mm512_roundscale_ps(t, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 f = _mm512_mul_ps(_mm512_sub_ps(t, n), _mm512_set1_ps(0.693147181f));
  __m512 p = _mm512_set1_ps(1.0f / 720.0f);
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f / 120.0f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f / 24.0f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f / 6.0f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
  p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(1.0f));
  return _mm512_scalef_ps(p, n);
}

/* v rounded to the nearest bf16, kept in float32. */
static inline __m512 round_bf16_ps(__m512 v) {
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32((__m256i)_mm512_cvtneps_pbh(v)), 16));
}

static inline __m512 sigmoid_ps(__m512 y) {
  const __m512 one = _mm512_set1_ps(1.0f);
  return _mm512_div_ps(one, _mm512_add_ps(one, exp_ps(_mm512_sub_ps(_mm512_setzero_ps(), y))));
}

/* d silu(y) / dy = s + y s (1 - s), s = sigmoid(y) */
static inline __m512 silu_grad_ps(__m512 y) {
  __m512 s = sigmoid_ps(y);
  return _mm512_fmadd_ps(_mm512_mul_ps(y, s), _mm512_sub_ps(_mm512_set1_ps(1.0f), s), s);
}

/* Adds a tile's two per-lane sums (channels c .. c+15) into a thread's partial sums [2, channels]. */
static inline void add_tile_sums(double *part, int64_t channels, int64_t c, __m512 first, __m512 second) {
  float f[16], g[16];
  _mm512_storeu_ps(f, first);
  _mm512_storeu_ps(g, second);
  for (int j = 0; j < 16 && c + j < channels; j++) { part[c + j] += f[j]; part[channels + c + j] += g[j]; }
}

/* Adds the threads' partial sums [nthreads, 2, channels] into sums [2, channels], in thread order. */
static inline void add_thread_sums(const double *parts, int nthreads, int64_t channels, double *sums) {
  for (int t = 0; t < nthreads; t++)
    for (int64_t i = 0; i < 2 * channels; i++) sums[i] += parts[(int64_t)t * 2 * channels + i];
}

/* Forward. Writes z = silu((x - mean) * invstd * gamma + beta), the batch mean and invstd (for the
 * backward pass) and updates the running statistics (unbiased variance) with the given momentum.
 * Returns 0, or -1 when memory ran out (nothing written then). */
int bn_silu_forward(const uint16_t *restrict x, uint16_t *restrict z, int64_t rows, int64_t channels,
                    const float *restrict gamma, const float *restrict beta, float eps, float momentum,
                    float *restrict running_mean, float *restrict running_var, float *restrict mean_out,
                    float *restrict invstd_out, int nthreads) {
  if (nthreads < 1) nthreads = 1;
  double *sum = calloc(2 * channels, sizeof(double));
  float *shift = malloc(3 * channels * sizeof(float));
  if (!sum || !shift) { free(sum); free(shift); return -1; }
  double *sumsq = sum + channels;
  float *scale = shift + channels, *bias = shift + 2 * channels;
  for (int64_t c = 0; c < channels; c++) {
    union { uint32_t u; float f; } v; v.u = ((uint32_t)x[c]) << 16; shift[c] = v.f;
  }
  /* one slot of partial sums per thread, added in thread order afterwards: the same result on every run */
  double *parts = calloc((size_t)nthreads * 2 * channels, sizeof(double));
  if (!parts) { free(sum); free(shift); return -1; }
  #pragma omp parallel num_threads(nthreads)
  {
    double *part = parts + (size_t)omp_get_thread_num() * 2 * channels;
    #pragma omp for schedule(static)
    for (int64_t r0 = 0; r0 < rows; r0 += TILE_ROWS) {
      int64_t r1 = r0 + TILE_ROWS < rows ? r0 + TILE_ROWS : rows;
      for (int64_t c = 0; c < channels; c += 16) {
        __mmask16 m = lane_mask(channels - c);
        __m512 sh = _mm512_maskz_loadu_ps(m, shift + c), s = _mm512_setzero_ps(), q = _mm512_setzero_ps();
        for (int64_t r = r0; r < r1; r++) {
          __m512 d = _mm512_maskz_sub_ps(m, load_bf16(x + r * channels + c, m), sh);
          s = _mm512_add_ps(s, d);
          q = _mm512_fmadd_ps(d, d, q);
        }
        add_tile_sums(part, channels, c, s, q);
      }
    }
  }
  add_thread_sums(parts, nthreads, channels, sum);
  free(parts);
  for (int64_t c = 0; c < channels; c++) {
    double m = sum[c] / (double)rows;
    double var = sumsq[c] / (double)rows - m * m;
    if (var < 0.0) var = 0.0;
    double mean = m + shift[c];
    float invstd = (float)(1.0 / sqrt(var + eps));
    mean_out[c] = (float)mean;
    invstd_out[c] = invstd;
    scale[c] = gamma[c] * invstd;
    bias[c] = beta[c] - (float)mean * scale[c];
    running_mean[c] = (1.0f - momentum) * running_mean[c] + momentum * (float)mean;
    running_var[c] = (1.0f - momentum) * running_var[c] + momentum * (float)(var * rows / (rows - 1.0));
  }
  #pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t r = 0; r < rows; r++) {
    for (int64_t c = 0; c < channels; c += 16) {
      __mmask16 m = lane_mask(channels - c);
      __m512 y = round_bf16_ps(_mm512_fmadd_ps(load_bf16(x + r * channels + c, m), _mm512_maskz_loadu_ps(m, scale + c),
                                 _mm512_maskz_loadu_ps(m, bias + c)));
      store_bf16(z + r * channels + c, _mm512_mul_ps(y, sigmoid_ps(y)), m);
    }
  }
  free(sum);
  free(shift);
  return 0;
}

/* Backward. From x, the output gradient gz and the forward's mean and invstd, writes the input gradient
 * gx and the parameter gradients grad_gamma, grad_beta. Row r of gz starts at gz + r * gz_stride: the
 * gradient of a channel slice (the backward of a concatenation) is read in place, without a copy.
 * Returns 0, or -1 when memory ran out. */
int bn_silu_backward(const uint16_t *restrict x, const uint16_t *restrict gz, int64_t gz_stride,
                     uint16_t *restrict gx, int64_t rows, int64_t channels, const float *restrict gamma, const float *restrict beta,
                     const float *restrict mean, const float *restrict invstd, float *restrict grad_gamma,
                     float *restrict grad_beta, int nthreads) {
  if (nthreads < 1) nthreads = 1;
  double *sum = calloc(2 * channels, sizeof(double));
  float *param = malloc(5 * channels * sizeof(float));
  if (!sum || !param) { free(sum); free(param); return -1; }
  double *sum_x = sum + channels;
  float *scale = param, *bias = param + channels, *k = param + 2 * channels, *a = param + 3 * channels,
        *b = param + 4 * channels;
  for (int64_t c = 0; c < channels; c++) {
    scale[c] = gamma[c] * invstd[c];
    bias[c] = beta[c] - mean[c] * scale[c];
  }
  double *parts = calloc((size_t)nthreads * 2 * channels, sizeof(double));
  if (!parts) { free(sum); free(param); return -1; }
  #pragma omp parallel num_threads(nthreads)
  {
    double *part = parts + (size_t)omp_get_thread_num() * 2 * channels;
    #pragma omp for schedule(static)
    for (int64_t r0 = 0; r0 < rows; r0 += TILE_ROWS) {
      int64_t r1 = r0 + TILE_ROWS < rows ? r0 + TILE_ROWS : rows;
      for (int64_t c = 0; c < channels; c += 16) {
        __mmask16 m = lane_mask(channels - c);
        __m512 sc = _mm512_maskz_loadu_ps(m, scale + c), bi = _mm512_maskz_loadu_ps(m, bias + c);
        __m512 mu = _mm512_maskz_loadu_ps(m, mean + c), s = _mm512_setzero_ps(), q = _mm512_setzero_ps();
        for (int64_t r = r0; r < r1; r++) {
          __m512 xv = load_bf16(x + r * channels + c, m);
          __m512 gy = round_bf16_ps(_mm512_mul_ps(load_bf16(gz + r * gz_stride + c, m), silu_grad_ps(round_bf16_ps(_mm512_fmadd_ps(xv, sc, bi)))));
          s = _mm512_add_ps(s, gy);
          q = _mm512_fmadd_ps(gy, _mm512_sub_ps(xv, mu), q);
        }
        add_tile_sums(part, channels, c, s, q);
      }
    }
  }
  add_thread_sums(parts, nthreads, channels, sum);
  free(parts);
  for (int64_t c = 0; c < channels; c++) {
    grad_beta[c] = (float)sum[c];
    grad_gamma[c] = (float)(sum_x[c] * invstd[c]);
    k[c] = gamma[c] * invstd[c];
    a[c] = (float)(sum[c] / (double)rows);
    b[c] = (float)(sum_x[c] / (double)rows) * invstd[c] * invstd[c];
  }
  #pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t r = 0; r < rows; r++) {
    for (int64_t c = 0; c < channels; c += 16) {
      __mmask16 m = lane_mask(channels - c);
      __m512 xv = load_bf16(x + r * channels + c, m);
      __m512 y = round_bf16_ps(_mm512_fmadd_ps(xv, _mm512_maskz_loadu_ps(m, scale + c), _mm512_maskz_loadu_ps(m, bias + c)));
      __m512 gy = round_bf16_ps(_mm512_mul_ps(load_bf16(gz + r * gz_stride + c, m), silu_grad_ps(y)));
      __m512 centred = _mm512_sub_ps(xv, _mm512_maskz_loadu_ps(m, mean + c));
      __m512 t = _mm512_sub_ps(_mm512_sub_ps(gy, _mm512_maskz_loadu_ps(m, a + c)),
                               _mm512_mul_ps(centred, _mm512_maskz_loadu_ps(m, b + c)));
      store_bf16(gx + r * channels + c, _mm512_mul_ps(t, _mm512_maskz_loadu_ps(m, k + c)), m);
    }
  }
  free(sum);
  free(param);
  return 0;
}
