// Fused CPU kernels for the predictor's KV-cached decode step (AVX-512), registered as
// torch.ops.c3jepa.{decode_attention, adaln, adaln_residual, bias_gelu}.
//
// At MPC batch sizes a decode block step spent more time in small ops than in its dense
// layers. decode_attention replaces the ten ops of AdaLNBlock.decode's attention (cache
// writes, query copy and scale, two batched products over 5-row matrices, exp, sum, divide,
// head merge) and the qkv bias: per (candidate, head) pair, with head dim 16 = one 512-bit
// register, it writes the frame's keys (transposed) and values, scores the frame's K
// queries against the history prefix (stored once per history) and the candidate's frames
// 0..pos+K (frame-causal), takes the max-subtracted softmax and writes the weighted values
// straight into the [M, K, H*16] layout the output projection reads. adaln and
// adaln_residual fuse the gated residual, layer norm and AdaLN modulation; bias_gelu the
// MLP's bias and exact GELU. Numbers and checks: docs/PREDICTOR.md, "Fused decode kernels".
#include <ATen/ATen.h>
#include <torch/library.h>
#include <ATen/Parallel.h>
#include <immintrin.h>

#include <cmath>
#include <tuple>
#include <vector>

namespace {

constexpr int64_t kHeadDim = 16;

// exp(x) for x <= 0 on 16 lanes: x = n ln2 + r with |r| <= ln2 / 2, exp(r) by its degree-6
// Taylor polynomial (relative error below 2e-7), times 2^n by scalef.
inline __m512 exp_nonpositive(__m512 x) {
  x = _mm512_max_ps(x, _mm512_set1_ps(-87.0f));
  const __m512 n = _mm512_roundscale_ps(_mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                        _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693145751953125f), x);  // ln2 in two parts
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428606765330187e-06f), r);
  __m512 p = _mm512_set1_ps(1.f / 720.f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 120.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 24.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f / 6.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(0.5f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.f));
  return _mm512_scalef_ps(p, n);
}

inline __mmask16 tail_mask(int64_t left) {
  return left >= 16 ? static_cast<__mmask16>(0xFFFF) : static_cast<__mmask16>((1u << left) - 1u);
}

// Scores of K queries against n keys stored transposed ([16, ld]) into scores[i * stride + l],
// and their running row maxima.
template <int K>
inline void score_keys(const float (*q)[kHeadDim], const float* keys, int64_t ld, int64_t n, float* scores,
                       int64_t stride, __m512* row_max) {
  for (int64_t l0 = 0; l0 < n; l0 += 16) {  // 16 keys at a time
    const __mmask16 mask = tail_mask(n - l0);
    __m512 acc[K];
    for (int i = 0; i < K; ++i) acc[i] = _mm512_setzero_ps();
    for (int64_t d = 0; d < kHeadDim; ++d) {
      const __m512 k_d = _mm512_maskz_loadu_ps(mask, keys + d * ld + l0);
      for (int i = 0; i < K; ++i) acc[i] = _mm512_fmadd_ps(_mm512_set1_ps(q[i][d]), k_d, acc[i]);
    }
    for (int i = 0; i < K; ++i) {
      _mm512_mask_storeu_ps(scores + i * stride + l0, mask, acc[i]);
      row_max[i] = _mm512_mask_max_ps(row_max[i], mask, row_max[i], acc[i]);
    }
  }
}

// out_i += sum_l weights[i * stride + l] * values[l] over n values [n, 16].
template <int K>
inline void weigh_values(const float* weights, int64_t stride, const float* values, int64_t n, __m512* out) {
  for (int64_t l = 0; l < n; ++l) {
    const __m512 v_l = _mm512_loadu_ps(values + l * kHeadDim);
    for (int i = 0; i < K; ++i) out[i] = _mm512_fmadd_ps(_mm512_set1_ps(weights[i * stride + l]), v_l, out[i]);
  }
}

// One (candidate m, head h) pair: the frame's K tokens attend to the P history-prefix keys
// (shared by every candidate of a history, so stored once) and to the candidate's own frames
// 0..pos+K. qkv_mh points at token 0's query of head h (rows `row` floats apart), bias_h at the
// head's q bias (k and v biases H*16 and 2*H*16 further); own keys [16, L] transposed, values
// [L, 16]; scores: scratch of K * stride floats; out_mh: token 0's output, rows H*16 apart.
template <int K>
void pair_attention(const float* qkv_mh, const float* bias_h, int64_t row, int64_t H, const float* prefix_keys,
                    const float* prefix_values, int64_t P, float* keys, float* values, int64_t L, int64_t pos,
                    float* scores, int64_t stride, float* out_mh, float scale) {
  const int64_t end = pos + K, part = H * kHeadDim;  // floats between q, k and v of one token
  const __m512 bq = _mm512_loadu_ps(bias_h), bk = _mm512_loadu_ps(bias_h + part),
               bv = _mm512_loadu_ps(bias_h + 2 * part);
  for (int i = 0; i < K; ++i) {  // this frame's keys (transposed) and values into the caches
    alignas(64) float k_in[kHeadDim];
    _mm512_store_ps(k_in, _mm512_add_ps(_mm512_loadu_ps(qkv_mh + i * row + part), bk));
    for (int64_t d = 0; d < kHeadDim; ++d) keys[d * L + pos + i] = k_in[d];
    _mm512_storeu_ps(values + (pos + i) * kHeadDim, _mm512_add_ps(_mm512_loadu_ps(qkv_mh + i * row + 2 * part), bv));
  }
  alignas(64) float q[K][kHeadDim];
  for (int i = 0; i < K; ++i)
    _mm512_store_ps(q[i], _mm512_mul_ps(_mm512_add_ps(_mm512_loadu_ps(qkv_mh + i * row), bq), _mm512_set1_ps(scale)));
  __m512 row_max[K];
  for (int i = 0; i < K; ++i) row_max[i] = _mm512_set1_ps(-INFINITY);
  score_keys<K>(q, prefix_keys, P, P, scores, stride, row_max);  // columns 0..P
  score_keys<K>(q, keys, L, end, scores + P, stride, row_max);     // columns P..P+end
  const int64_t n = P + end;
  float inv_sum[K];
  for (int i = 0; i < K; ++i) {  // scores -> exp(score - row max), and the row sums
    const __m512 m_i = _mm512_set1_ps(_mm512_reduce_max_ps(row_max[i]));
    __m512 sum = _mm512_setzero_ps();
    for (int64_t l0 = 0; l0 < n; l0 += 16) {
      float* s = scores + i * stride + l0;
      const __m512 e = _mm512_maskz_mov_ps(tail_mask(n - l0), exp_nonpositive(_mm512_sub_ps(_mm512_loadu_ps(s), m_i)));
      _mm512_storeu_ps(s, e);
      sum = _mm512_add_ps(sum, e);
    }
    inv_sum[i] = 1.f / _mm512_reduce_add_ps(sum);
  }
  __m512 out[K];
  for (int i = 0; i < K; ++i) out[i] = _mm512_setzero_ps();
  weigh_values<K>(scores, stride, prefix_values, P, out);
  weigh_values<K>(scores + P, stride, values, end, out);
  for (int i = 0; i < K; ++i)
    _mm512_storeu_ps(out_mh + i * H * kHeadDim, _mm512_mul_ps(out[i], _mm512_set1_ps(inv_sum[i])));
}

template <int K>
void run_pairs(const float* qkv, const float* bias, int64_t M, int64_t H, const float* prefix_keys,
               const float* prefix_values, int64_t N, int64_t P, float* keys, float* values, int64_t L, int64_t pos,
               float* out) {
  const int64_t row = 3 * H * kHeadDim, stride = (P + pos + K + 15) / 16 * 16 + 16;
  const float scale = 1.0f / std::sqrt(static_cast<float>(kHeadDim));
  at::parallel_for(0, M * H, 16, [&](int64_t b0, int64_t b1) {
    std::vector<float> scores(K * stride);
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t m = b / H, h = b % H, hist = (m / N) * H + h;  // the pair's history prefix
      pair_attention<K>(qkv + m * K * row + h * kHeadDim, bias + h * kHeadDim, row, H,
                        prefix_keys + hist * kHeadDim * P, prefix_values + hist * P * kHeadDim, P,
                        keys + b * kHeadDim * L, values + b * L * kHeadDim, L, pos, scores.data(), stride,
                        out + m * K * H * kHeadDim + h * kHeadDim, scale);
    }
  });
}

// qkv [M, K, 3, H, 16] before its bias, qkv_bias [3*H*16]; the history prefix of each of the B
// histories, prefix_k_t [B*H, 16, P] and prefix_v [B*H, P, 16] (M = B*N candidates, candidate m
// on history m / N); the candidates' own frames k_t [M*H, 16, L] and v [M*H, L, 16], this frame
// written at pos..pos+K -> attention output [M, K, H*16].
at::Tensor decode_attention(const at::Tensor& qkv, const at::Tensor& qkv_bias, const at::Tensor& prefix_k_t,
                            const at::Tensor& prefix_v, at::Tensor& k_t, at::Tensor& v, int64_t pos) {
  TORCH_CHECK(qkv.dim() == 5 && qkv.size(2) == 3 && qkv.size(4) == kHeadDim,
              "decode_attention: qkv must be [M, K, 3, H, 16], got ", qkv.sizes());
  const int64_t M = qkv.size(0), K = qkv.size(1), H = qkv.size(3);
  TORCH_CHECK(qkv_bias.dim() == 1 && qkv_bias.numel() == 3 * H * kHeadDim,
              "decode_attention: qkv_bias must be [3*H*16], got ", qkv_bias.sizes());
  TORCH_CHECK(prefix_k_t.dim() == 3 && prefix_k_t.size(0) % H == 0 && prefix_k_t.size(0) > 0 &&
                  M % (prefix_k_t.size(0) / H) == 0 && prefix_k_t.size(1) == kHeadDim,
              "decode_attention: prefix_k_t must be [B*H, 16, P] with M a multiple of B, got ", prefix_k_t.sizes());
  const int64_t B = prefix_k_t.size(0) / H, P = prefix_k_t.size(2);
  TORCH_CHECK(prefix_v.dim() == 3 && prefix_v.size(0) == B * H && prefix_v.size(1) == P &&
                  prefix_v.size(2) == kHeadDim,
              "decode_attention: prefix_v must be [B*H, P, 16], got ", prefix_v.sizes());
  TORCH_CHECK(k_t.dim() == 3 && k_t.size(0) == M * H && k_t.size(1) == kHeadDim,
              "decode_attention: k_t must be [M*H, 16, L], got ", k_t.sizes());
  const int64_t L = k_t.size(2);
  TORCH_CHECK(v.dim() == 3 && v.size(0) == M * H && v.size(1) == L && v.size(2) == kHeadDim,
              "decode_attention: v must be [M*H, L, 16], got ", v.sizes());
  TORCH_CHECK(pos >= 0 && pos + K <= L, "decode_attention: frame at ", pos, "..", pos + K, " outside a cache of ", L);
  for (const at::Tensor* t : {&qkv, &qkv_bias, &prefix_k_t, &prefix_v, static_cast<const at::Tensor*>(&k_t),
                              static_cast<const at::Tensor*>(&v)})
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == at::kFloat && t->is_contiguous(),
                "decode_attention: tensors must be contiguous float32 on the CPU");
  auto out = at::empty({M, K, H * kHeadDim}, qkv.options());
  const float *q = qkv.data_ptr<float>(), *b = qkv_bias.data_ptr<float>();
  const float *pk = prefix_k_t.data_ptr<float>(), *pv = prefix_v.data_ptr<float>();
  float *keys = k_t.data_ptr<float>(), *values = v.data_ptr<float>(), *o = out.data_ptr<float>();
  const int64_t N = M / B;
  switch (K) {
    case 1: run_pairs<1>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 2: run_pairs<2>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 3: run_pairs<3>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 4: run_pairs<4>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 5: run_pairs<5>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 6: run_pairs<6>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 7: run_pairs<7>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    case 8: run_pairs<8>(q, b, M, H, pk, pv, N, P, keys, values, L, pos, o); break;
    default: TORCH_CHECK(false, "decode_attention: built for 1..8 tokens per frame, got ", K);
  }
  return out;
}

// x' = x + gate * (a + a_bias) (residual), h = layer_norm(x') * (scale + scale_offset) + shift, without
// elementwise affine. x, a [M, K, W] contiguous; gate, shift, scale [M, 1, W] views with unit
// stride along W (chunks of the per-frame modulation). Without a residual x' = x.
void check_adaln(const at::Tensor& x, const std::vector<const at::Tensor*>& mods) {
  TORCH_CHECK(x.dim() == 3 && x.is_contiguous() && x.scalar_type() == at::kFloat && x.device().is_cpu(),
              "adaln: x must be a contiguous float32 CPU [M, K, W], got ", x.sizes());
  TORCH_CHECK(x.size(2) % 16 == 0 && x.size(2) <= 1024, "adaln: width must be a multiple of 16 up to 1024, got ",
              x.size(2));
  for (const at::Tensor* t : mods)
    TORCH_CHECK(t->dim() == 3 && t->size(0) == x.size(0) && t->size(1) == 1 && t->size(2) == x.size(2) &&
                    t->stride(2) == 1 && t->scalar_type() == at::kFloat && t->device().is_cpu(),
                "adaln: modulation chunks must be float32 CPU [M, 1, W] with unit stride, got ", t->sizes());
}

void adaln_rows(const at::Tensor& x, const at::Tensor* a, const at::Tensor* a_bias, const at::Tensor* gate,
                const at::Tensor& shift,
                const at::Tensor& scale, double scale_offset, double eps, at::Tensor* x_out, at::Tensor& h) {
  const int64_t K = x.size(1), W = x.size(2), nv = W / 16;
  const float* xin = x.data_ptr<float>();
  const float* ain = a ? a->data_ptr<float>() : nullptr;
  const float* ab = a_bias ? a_bias->data_ptr<float>() : nullptr;
  const float* g = gate ? gate->data_ptr<float>() : nullptr;
  const float *sh = shift.data_ptr<float>(), *sc = scale.data_ptr<float>();
  const int64_t gs = gate ? gate->stride(0) : 0, shs = shift.stride(0), scs = scale.stride(0);
  float* xo = x_out ? x_out->data_ptr<float>() : nullptr;
  float* ho = h.data_ptr<float>();
  const float inv_w = 1.f / static_cast<float>(W), offset = static_cast<float>(scale_offset);
  at::parallel_for(0, x.size(0) * K, 32, [&](int64_t r0, int64_t r1) {
    __m512 v[64];
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t m = r / K;
      __m512 sum = _mm512_setzero_ps();
      for (int64_t c = 0; c < nv; ++c) {
        __m512 xv = _mm512_loadu_ps(xin + r * W + 16 * c);
        if (ain) {
          const __m512 av = _mm512_add_ps(_mm512_loadu_ps(ain + r * W + 16 * c), _mm512_loadu_ps(ab + 16 * c));
          xv = _mm512_fmadd_ps(_mm512_loadu_ps(g + m * gs + 16 * c), av, xv);
        }
        v[c] = xv;
        sum = _mm512_add_ps(sum, xv);
      }
      const __m512 mean = _mm512_set1_ps(_mm512_reduce_add_ps(sum) * inv_w);
      __m512 sq = _mm512_setzero_ps();
      for (int64_t c = 0; c < nv; ++c) {
        if (xo) _mm512_storeu_ps(xo + r * W + 16 * c, v[c]);
        const __m512 dv = _mm512_sub_ps(v[c], mean);
        sq = _mm512_fmadd_ps(dv, dv, sq);
      }
      const __m512 rstd = _mm512_set1_ps(1.f / std::sqrt(_mm512_reduce_add_ps(sq) * inv_w + static_cast<float>(eps)));
      for (int64_t c = 0; c < nv; ++c) {
        const __m512 s = _mm512_add_ps(_mm512_loadu_ps(sc + m * scs + 16 * c), _mm512_set1_ps(offset));
        const __m512 n = _mm512_mul_ps(_mm512_sub_ps(v[c], mean), rstd);
        _mm512_storeu_ps(ho + r * W + 16 * c, _mm512_fmadd_ps(n, s, _mm512_loadu_ps(sh + m * shs + 16 * c)));
      }
    }
  });
}

at::Tensor adaln(const at::Tensor& x, const at::Tensor& shift, const at::Tensor& scale, double scale_offset,
                 double eps) {
  check_adaln(x, {&shift, &scale});
  at::Tensor h = at::empty_like(x);
  adaln_rows(x, nullptr, nullptr, nullptr, shift, scale, scale_offset, eps, nullptr, h);
  return h;
}

std::tuple<at::Tensor, at::Tensor> adaln_residual(const at::Tensor& x, const at::Tensor& a, const at::Tensor& a_bias,
                                                  const at::Tensor& gate, const at::Tensor& shift,
                                                  const at::Tensor& scale, double scale_offset, double eps) {
  check_adaln(x, {&gate, &shift, &scale});
  TORCH_CHECK(a.sizes() == x.sizes() && a.is_contiguous() && a.scalar_type() == at::kFloat,
              "adaln_residual: a must be a contiguous float32 tensor shaped like x");
  TORCH_CHECK(a_bias.dim() == 1 && a_bias.numel() == x.size(2) && a_bias.is_contiguous() &&
                  a_bias.scalar_type() == at::kFloat,
              "adaln_residual: a_bias must be a contiguous float32 [W]");
  at::Tensor x_out = at::empty_like(x), h = at::empty_like(x);
  adaln_rows(x, &a, &a_bias, &gate, shift, scale, scale_offset, eps, &x_out, h);
  return {x_out, h};
}

// out = gelu(h + bias), the exact (erf) GELU: gelu(x) = x - x/2 erfc(x/sqrt2) for x >= 0 and
// x/2 erfc(-x/sqrt2) below, with erfc(z) = t exp(-z^2 + p(t)), t = 1/(1 + z/2) (Numerical
// Recipes' Chebyshev fit, relative error below 1.2e-7). h [..., n] contiguous, bias [n].
inline __m512 gelu16(__m512 x) {
  const __m512 z = _mm512_mul_ps(_mm512_abs_ps(x), _mm512_set1_ps(0.70710678118654752f));
  const __m512 t = _mm512_div_ps(_mm512_set1_ps(1.f), _mm512_fmadd_ps(z, _mm512_set1_ps(0.5f), _mm512_set1_ps(1.f)));
  static const float c[10] = {-1.26551223f, 1.00002368f, 0.37409196f, 0.09678418f, -0.18628806f,
                              0.27886807f,  -1.13520398f, 1.48851587f, -0.82215223f, 0.17087277f};
  __m512 p = _mm512_set1_ps(c[9]);
  for (int i = 8; i >= 0; --i) p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(c[i]));
  const __m512 e = exp_nonpositive(_mm512_min_ps(_mm512_fnmadd_ps(z, z, p), _mm512_setzero_ps()));
  const __m512 half_x_erfc = _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(0.5f), x), _mm512_mul_ps(t, e));
  const __mmask16 neg = _mm512_cmp_ps_mask(x, _mm512_setzero_ps(), _CMP_LT_OQ);
  return _mm512_mask_blend_ps(neg, _mm512_sub_ps(x, half_x_erfc), half_x_erfc);
}

at::Tensor bias_gelu(const at::Tensor& h, const at::Tensor& bias) {
  TORCH_CHECK(h.is_contiguous() && h.scalar_type() == at::kFloat && h.device().is_cpu() && h.dim() >= 1,
              "bias_gelu: h must be a contiguous float32 CPU tensor, got ", h.sizes());
  const int64_t n = h.size(-1);
  TORCH_CHECK(bias.dim() == 1 && bias.numel() == n && bias.is_contiguous() && bias.scalar_type() == at::kFloat,
              "bias_gelu: bias must be a contiguous float32 [", n, "], got ", bias.sizes());
  at::Tensor out = at::empty_like(h);
  const float *in = h.data_ptr<float>(), *b = bias.data_ptr<float>();
  float* o = out.data_ptr<float>();
  at::parallel_for(0, h.numel() / n, 32, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r)
      for (int64_t c0 = 0; c0 < n; c0 += 16) {
        const __mmask16 mask = tail_mask(n - c0);
        const __m512 x =
            _mm512_add_ps(_mm512_maskz_loadu_ps(mask, in + r * n + c0), _mm512_maskz_loadu_ps(mask, b + c0));
        _mm512_mask_storeu_ps(o + r * n + c0, mask, gelu16(x));
      }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(c3jepa, m) {
  m.def("decode_attention(Tensor qkv, Tensor qkv_bias, Tensor prefix_k_t, Tensor prefix_v, Tensor(a!) k_t, "
        "Tensor(b!) v, int pos) -> Tensor");
  m.def("adaln(Tensor x, Tensor shift, Tensor scale, float scale_offset, float eps) -> Tensor");
  m.def("adaln_residual(Tensor x, Tensor a, Tensor a_bias, Tensor gate, Tensor shift, Tensor scale, "
        "float scale_offset, float eps) -> (Tensor, Tensor)");
  m.def("bias_gelu(Tensor h, Tensor bias) -> Tensor");
}

TORCH_LIBRARY_IMPL(c3jepa, CPU, m) {
  m.impl("decode_attention", &decode_attention);
  m.impl("adaln", &adaln);
  m.impl("adaln_residual", &adaln_residual);
  m.impl("bias_gelu", &bias_gelu);
}
