/* Input gradient of a depthwise 2-D convolution on bfloat16 channels-last tensors (AVX-512 with
 * AVX512_BF16), for activescrew's CPU trainer.
 *
 * Why: oneDNN's bfloat16 input-gradient kernel for strided depthwise convs is 10-30x slower on the CPU
 * than its float32 one, and the float32 route needs three conversions over memory. This computes
 * gx[n, ih, iw, c] = sum over taps (kh, kw) with ih = oh * stride - pad + kh (and the same for w) of
 * g[n, oh, ow, c] * w[kh, kw, c] in float32 and rounds once to bfloat16 (to nearest even).
 *
 * Layout: g is [N, Ho, Wo, C] and gx is [N, H, W, C] (channels last, contiguous); the weights come as
 * float32 [k_h * k_w, C] (tap-major). Built together with bn_silu_bf16.c; see that file.
 */
#include "bf16_avx512.h"

#include <stdlib.h>

/* Returns 0, -1 when an argument is out of range (kernel height at most 16), -2 when memory ran out;
 * nothing is written on failure. */
int dwconv_input_grad(const uint16_t *restrict g, const float *restrict weight, uint16_t *restrict gx, int64_t n,
                      int64_t channels, int64_t height, int64_t width, int64_t out_h, int64_t out_w, int64_t k_h,
                      int64_t k_w, int64_t stride_h, int64_t stride_w, int64_t pad_h, int64_t pad_w, int nthreads) {
  if (nthreads < 1) nthreads = 1;
  if (n < 0 || channels < 1 || height < 1 || width < 1 || out_h < 1 || out_w < 1 || k_h < 1 || k_w < 1 ||
      k_h > 16 || stride_h < 1 || stride_w < 1 || pad_h < 0 || pad_w < 0)
    return -1;
  /* which (tap, output column) pairs reach each input column: worked out once, not per pixel */
  int64_t *col_tap = malloc(sizeof(int64_t) * 2 * width * k_w);
  int64_t *col_count = malloc(sizeof(int64_t) * width);
  if (!col_tap || !col_count) { free(col_tap); free(col_count); return -2; }
  for (int64_t iw = 0; iw < width; iw++) {
    int64_t count = 0;
    for (int64_t kw = 0; kw < k_w; kw++) {
      int64_t tw = iw + pad_w - kw;
      if (tw < 0 || tw % stride_w || tw / stride_w >= out_w) continue;
      col_tap[2 * (iw * k_w + count)] = kw;
      col_tap[2 * (iw * k_w + count) + 1] = tw / stride_w;
      count++;
    }
    col_count[iw] = count;
  }
  #pragma omp parallel for schedule(static) num_threads(nthreads)
  for (int64_t row = 0; row < n * height; row++) {
    int64_t b = row / height, ih = row % height;
    int64_t row_kh[16], row_oh[16], rows_in = 0;  /* k_h <= 16, checked above */
    for (int64_t kh = 0; kh < k_h; kh++) {
      int64_t th = ih + pad_h - kh;
      if (th < 0 || th % stride_h || th / stride_h >= out_h) continue;
      row_kh[rows_in] = kh;
      row_oh[rows_in] = th / stride_h;
      rows_in++;
    }
    for (int64_t iw = 0; iw < width; iw++) {
      uint16_t *out = gx + ((b * height + ih) * width + iw) * channels;
      const int64_t *taps = col_tap + 2 * iw * k_w;
      for (int64_t c = 0; c < channels; c += 16) {
        __mmask16 m = lane_mask(channels - c);
        __m512 acc = _mm512_setzero_ps();
        for (int64_t i = 0; i < rows_in; i++) {
          const uint16_t *src_row = g + (b * out_h + row_oh[i]) * out_w * channels + c;
          const float *w_row = weight + row_kh[i] * k_w * channels + c;
          for (int64_t j = 0; j < col_count[iw]; j++) {
            acc = _mm512_fmadd_ps(load_bf16(src_row + taps[2 * j + 1] * channels, m),
                                  _mm512_maskz_loadu_ps(m, w_row + taps[2 * j] * channels), acc);
          }
        }
        store_bf16(out + c, acc, m);
      }
    }
  }
  free(col_tap);
  free(col_count);
  return 0;
}
