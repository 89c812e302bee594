// Fused kernels of a fixed-shape decoding pass on CUDA (src/model/fused.rs; docs/device.md,
// "Fused kernels and the warm-up"). A replayed pass is bound by how many kernels it
// launches, not by arithmetic: each kernel here does what two to seven of candle's did, on
// the layouts the products around it want. Arithmetic is in f32; T is the model's dtype.
//
// Built to PTX by build.rs (nvcc, CUDA_COMPUTE_CAP) when the `cuda` feature is on.
#include <cuda_bf16.h>
#include <cuda_fp16.h>
#include <stdint.h>

__device__ __forceinline__ float to_f(float x) { return x; }
__device__ __forceinline__ float to_f(__half x) { return __half2float(x); }
__device__ __forceinline__ float to_f(__nv_bfloat16 x) { return __bfloat162float(x); }
template <typename T> __device__ __forceinline__ T from_f(float x);
template <> __device__ __forceinline__ float from_f<float>(float x) { return x; }
template <> __device__ __forceinline__ __half from_f<__half>(float x) { return __float2half(x); }
template <> __device__ __forceinline__ __nv_bfloat16 from_f<__nv_bfloat16>(float x) {
  return __float2bfloat16(x);
}

// Block-wide reduction of one float (max or sum); every thread gets the result.
template <bool MAX>
__device__ float block_reduce(float v, float *shared) {
  for (int o = 16; o > 0; o /= 2) {
    float w = __shfl_xor_sync(0xffffffff, v, o);
    v = MAX ? fmaxf(v, w) : v + w;
  }
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, warps = blockDim.x / 32;
  __syncthreads();  // `shared` may still be read by a previous reduction
  if (lane == 0) shared[warp] = v;
  __syncthreads();
  v = lane < warps ? shared[lane] : (MAX ? -INFINITY : 0.0f);
  for (int o = 16; o > 0; o /= 2) {
    float w = __shfl_xor_sync(0xffffffff, v, o);
    v = MAX ? fmaxf(v, w) : v + w;
  }
  return v;
}

// The q, k, v rows of a pass out of the q/k/v product (bt × (qd + 2 kvd), sequence-major
// rows, optional bias): q rotated into q_out (b × heads × t × hd); k rotated and v as it is
// written straight into the caches (b·replicas × kvh × cap × hd) at the rows' positions
// `pos` (t), sequence s's rows into cache sequences s·replicas .. (s + 1)·replicas (a
// prompt that every sequence shares runs once). Rotary pairs: (j, j + hd/2) for `halves`,
// (2j, 2j + 1) otherwise; cos and sin are positions × hd/2. Grid (b·t, heads + 2 kvh),
// block hd/2.
template <typename T>
__device__ void rope_store(const T *qkv, const T *bias, const T *cos, const T *sin,
                           const uint32_t *pos, T *q_out, T *k_cache, T *v_cache, int t,
                           int heads, int kvh, int hd, int cap, int halves, int replicas) {
  const int row = blockIdx.x, s = row / t, i = row % t, h = blockIdx.y, j = threadIdx.x;
  const int half = hd / 2, width = (heads + 2 * kvh) * hd;
  const int col = h * hd;  // q heads, then k heads, then v heads: the product's columns
  const int a = halves ? j : 2 * j, b = halves ? j + half : 2 * j + 1;
  const T *src = qkv + (size_t)row * width + col;
  float x0 = to_f(src[a]), x1 = to_f(src[b]);
  if (bias) {
    // Rounded to T as the unfused bias add was.
    x0 = to_f(from_f<T>(x0 + to_f(bias[col + a])));
    x1 = to_f(from_f<T>(x1 + to_f(bias[col + b])));
  }
  const uint32_t p = pos[i];
  if (h >= heads + kvh) {
    for (int c = 0; c < replicas; ++c) {
      const size_t seq = (size_t)s * replicas + c;
      T *dst = v_cache + ((seq * kvh + (h - heads - kvh)) * cap + p) * hd;
      dst[a] = from_f<T>(x0);
      dst[b] = from_f<T>(x1);
    }
    return;
  }
  const float c = to_f(cos[(size_t)p * half + j]), sn = to_f(sin[(size_t)p * half + j]);
  const T y0 = from_f<T>(x0 * c - x1 * sn), y1 = from_f<T>(x0 * sn + x1 * c);
  if (h < heads) {
    T *dst = q_out + (((size_t)s * heads + h) * t + i) * hd;
    dst[a] = y0;
    dst[b] = y1;
    return;
  }
  for (int r = 0; r < replicas; ++r) {
    const size_t seq = (size_t)s * replicas + r;
    T *dst = k_cache + ((seq * kvh + (h - heads)) * cap + p) * hd;
    dst[a] = y0;
    dst[b] = y1;
  }
}

// Softmax of attention scores (g × r × n: g = b·kvh, r = group·t rows, row g_h·t + i of a
// group is pass row i) over the positions up to the row's own (`pos[i]`; later ones get
// weight 0), written chunk-major (g × n/chunk × r × chunk) for the chunked product with the
// values. Grid g·r, block a multiple of 32.
template <typename T>
__device__ void masked_softmax(const T *att, const uint32_t *pos, T *out, int r, int t, int n,
                               int chunk) {
  __shared__ float shared[32];
  const int row = blockIdx.x, gi = row / r, ri = row % r;
  const int limit = (int)pos[ri % t];  // columns 0..=limit
  const T *x = att + (size_t)row * n;
  float m = -INFINITY;
  for (int j = threadIdx.x; j <= limit && j < n; j += blockDim.x) m = fmaxf(m, to_f(x[j]));
  m = block_reduce<true>(m, shared);
  float sum = 0.0f;
  for (int j = threadIdx.x; j <= limit && j < n; j += blockDim.x) sum += __expf(to_f(x[j]) - m);
  sum = block_reduce<false>(sum, shared);
  const float inv = 1.0f / sum;
  const int chunks = n / chunk;
  for (int j = threadIdx.x; j < n; j += blockDim.x) {
    const float w = j <= limit ? __expf(to_f(x[j]) - m) * inv : 0.0f;
    const int c = j / chunk, k = j % chunk;
    out[(((size_t)gi * chunks + c) * r + ri) * chunk + k] = from_f<T>(w);
  }
}

// The chunked product's partial sums (g × chunks × r × hd) summed over the chunks into the
// rows of the output projection (b·t × heads·hd): head kv·group + g_h of pass row i of
// sequence s. Grid (b·t, heads), block hd.
template <typename T>
__device__ void chunk_sum(const T *y, T *o, int t, int heads, int kvh, int hd, int chunks) {
  const int row = blockIdx.x, s = row / t, i = row % t, h = blockIdx.y, e = threadIdx.x;
  const int group = heads / kvh, kv = h / group, gh = h % group, r = group * t;
  const size_t gi = (size_t)s * kvh + kv;
  float acc = 0.0f;
  for (int c = 0; c < chunks; ++c) acc += to_f(y[((gi * chunks + c) * r + gh * t + i) * hd + e]);
  o[((size_t)row * heads + h) * hd + e] = from_f<T>(acc);
}

// SwiGLU of the gate/up product (rows × 2f: gate, then up): silu(gate) · up (rows × f).
template <typename T>
__device__ void silu_mul(const T *gu, T *out, int f, int total) {
  const int k = blockIdx.x * blockDim.x + threadIdx.x;
  if (k >= total) return;
  const int row = k / f, j = k % f;
  const float g = to_f(gu[(size_t)row * 2 * f + j]), u = to_f(gu[(size_t)row * 2 * f + f + j]);
  out[k] = from_f<T>(g / (1.0f + __expf(-g)) * u);
}

// The residual add and the RMS norm after it: sum = x + y (rounded to T), h = sum / rms ·
// w. Grid rows, block a multiple of 32.
template <typename T>
__device__ void add_rms_norm(const T *x, const T *y, const T *w, T *sum, T *h, int d,
                             float eps) {
  __shared__ float shared[32];
  const size_t base = (size_t)blockIdx.x * d;
  float ss = 0.0f;
  for (int j = threadIdx.x; j < d; j += blockDim.x) {
    const T v = from_f<T>(to_f(x[base + j]) + to_f(y[base + j]));
    sum[base + j] = v;
    ss += to_f(v) * to_f(v);
  }
  ss = block_reduce<false>(ss, shared);
  const float scale = rsqrtf(ss / d + eps);
  for (int j = threadIdx.x; j < d; j += blockDim.x)
    h[base + j] = from_f<T>(to_f(sum[base + j]) * scale * to_f(w[j]));
}

#define INSTANCES(T, NAME)                                                                    \
  extern "C" __global__ void rope_store_##NAME(                                               \
      const T *qkv, const T *bias, const T *cos, const T *sin, const uint32_t *pos, T *q_out, \
      T *k_cache, T *v_cache, int t, int heads, int kvh, int hd, int cap, int halves,         \
      int replicas) {                                                                         \
    rope_store<T>(qkv, bias, cos, sin, pos, q_out, k_cache, v_cache, t, heads, kvh, hd, cap,  \
                  halves, replicas);                                                          \
  }                                                                                           \
  extern "C" __global__ void masked_softmax_##NAME(const T *att, const uint32_t *pos, T *out, \
                                                   int r, int t, int n, int chunk) {          \
    masked_softmax<T>(att, pos, out, r, t, n, chunk);                                         \
  }                                                                                           \
  extern "C" __global__ void chunk_sum_##NAME(const T *y, T *o, int t, int heads, int kvh,    \
                                              int hd, int chunks) {                           \
    chunk_sum<T>(y, o, t, heads, kvh, hd, chunks);                                            \
  }                                                                                           \
  extern "C" __global__ void silu_mul_##NAME(const T *gu, T *out, int f, int total) {         \
    silu_mul<T>(gu, out, f, total);                                                           \
  }                                                                                           \
  extern "C" __global__ void add_rms_norm_##NAME(const T *x, const T *y, const T *w, T *sum,  \
                                                 T *h, int d, float eps) {                    \
    add_rms_norm<T>(x, y, w, sum, h, d, eps);                                                 \
  }

INSTANCES(float, f32)
INSTANCES(__half, f16)
INSTANCES(__nv_bfloat16, bf16)
