/* Helpers shared by activescrew's bf16 CPU kernels: the CPU check, lane masks, bf16 loads and stores. */
#ifndef ACTIVESCREW_BF16_AVX512_H
#define ACTIVESCREW_BF16_AVX512_H

#if !defined(__AVX512F__) || !defined(__AVX512BW__) || !defined(__AVX512VL__) || !defined(__AVX512BF16__)
#error "needs AVX512F, AVX512BW, AVX512VL and AVX512_BF16"
#endif

#include <immintrin.h>
#include <stdint.h>

/* The first `width` of 16 lanes (all 16 from 16 on). */
static inline __mmask16 lane_mask(int64_t width) {
  return width >= 16 ? (__mmask16)0xffff : (__mmask16)((1u << width) - 1u);
}

/* 16 bf16 values (masked lanes read as 0) widened to float32. */
static inline __m512 load_bf16(const uint16_t *p, __mmask16 m) {
  __m256i raw = _mm256_maskz_loadu_epi16(m, p);
  return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(raw), 16));
}

/* 16 float32 values rounded to bf16 (nearest even) and stored in the masked lanes. */
static inline void store_bf16(uint16_t *p, __m512 v, __mmask16 m) {
  _mm256_mask_storeu_epi16(p, m, (__m256i)_mm512_cvtneps_pbh(v));
}

#endif
