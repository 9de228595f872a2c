// CPU kernels of the network's non-convolution hot spots and of the census loss, built on first use by
// mmsf/ops/cpu_kernels.py (torch.utils.cpp_extension, -O3 -march=native) and registered as torch operators
// mmsf_cpu::*. The network's are for inference (no autograd formulas); census_mean has its backward
// (census_mean_backward), wrapped in an autograd function by mmsf/ops/cpu_kernels.py.
//
// cost_volume_leaky: the released compute_cost_volume (models/modules_sceneflow.py) at max displacement 4
//   with its LeakyReLU, mean over channels of feat1 * shifted feat2, zero outside; float32 accumulation.
// splat: summation splatting onto 4 target pixels per source pixel (the scatter of
//   mmsf/ops/splatting.py), adding every output element's contributions in the scatter's order
//   (corner, then source pixel), each product rounded before it is added: bit-identical to it.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <tuple>
#include <type_traits>
#include <vector>

namespace {

constexpr int64_t kLanes = 16;  // one AVX-512 register of float32 (split by the compiler elsewhere)
constexpr int64_t kRadius = 4;
constexpr int64_t kSide = 2 * kRadius + 1;
typedef float Lanes __attribute__((vector_size(kLanes * sizeof(float))));

inline Lanes load(const float* p) {
  Lanes v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}

// The cost volume's output rows, in pairs (y, y + 1): a padded feat2 row y + j serves row y at dy = j and
// row y + 1 at dy = j - 1, so per block of kLanes columns its 9 column shifts are loaded once for both and
// the 2 x 9 sums stay in registers over all channels. `Rows` knows the packed layout (float32 or bf16
// channel pairs) and adds one row's products over all channels into 9 sums: rows.both(b, y, j, x0, s0, s1)
// for both rows, rows.one(b, y + row, j, x0, s) for one. out (B, 81, H, W): channel dy * 9 + dx pairs
// (y, x) with (y + dy - 4, x + dx - 4); planes, or pixels of 81 channels (a channels-last map).
template <typename Rows>
void cost_volume_pairs(const Rows& rows, float* out, bool channels_last, int64_t p0, int64_t p1,
                       int64_t channels, int64_t height, int64_t width, int64_t wq, float slope) {
  const float channels_f = static_cast<float>(channels);  // the mean divides, as torch.mean
  const int64_t pairs = (height + 1) / 2;
  constexpr int64_t depth = kSide * kSide;
  auto store = [&](const Lanes* sums, int64_t b, int64_t y, int64_t dy, int64_t x0) {
    const int64_t lanes = std::min(kLanes, width - x0);
    for (int64_t dx = 0; dx < kSide; ++dx) {
      const int64_t d = dy * kSide + dx;
      float* o = channels_last ? out + ((b * height + y) * width + x0) * depth + d
                               : out + ((b * depth + d) * height + y) * width + x0;
      const int64_t step = channels_last ? depth : 1;
      for (int64_t i = 0; i < lanes; ++i) {
        const float v = sums[dx][i] / channels_f;
        o[i * step] = v >= 0.0f ? v : v * slope;
      }
    }
  };
  for (int64_t pair = p0; pair < p1; ++pair) {
    const int64_t b = pair / pairs, y = (pair % pairs) * 2;
    const bool second = y + 1 < height;
    for (int64_t x0 = 0; x0 < wq; x0 += kLanes) {
      for (int64_t j = 0; j <= kSide; ++j) {
        const bool first_row = j < kSide, second_row = second && j > 0;
        Lanes s0[kSide] = {}, s1[kSide] = {};
        if (first_row && second_row) {
          rows.both(b, y, j, x0, s0, s1);
          store(s0, b, y, j, x0);
          store(s1, b, y + 1, j - 1, x0);
        } else if (first_row) {
          rows.one(b, y, j, x0, s0);
          store(s0, b, y, j, x0);
        } else if (second_row) {
          rows.one(b, y + 1, j, x0, s1);
          store(s1, b, y + 1, j - 1, x0);
        }
      }
    }
  }
}

#pragma GCC push_options
#pragma GCC optimize("fp-contract=fast")
// float32 features: feat1 (B, H, C, Wq) with Wq a multiple of kLanes, feat2 zero-padded (B, H + 8, C,
// Wq + 8) with pixel (y, x) at (y + 4, x + 4); rows outer, so the channels of one row are one run of memory.
struct FloatRows {
  const float* feat1;
  const float* feat2;
  int64_t channels, height, wq;
  // Row y's products with padded feat2 row y0 + j, where y0 is the pair's first row.
  void one(int64_t b, int64_t y, int64_t j, int64_t x0, Lanes* s) const {
    const int64_t wp = wq + 2 * kRadius, hp = height + 2 * kRadius, y0 = y - (y % 2);
    const float* a = feat1 + (b * height + y) * channels * wq + x0;
    const float* r = feat2 + (b * hp + y0 + j) * channels * wp + x0;
    for (int64_t c = 0; c < channels; ++c, a += wq, r += wp) {
      const Lanes u = load(a);
      for (int64_t dx = 0; dx < kSide; ++dx) s[dx] += u * load(r + dx);
    }
  }
  void both(int64_t b, int64_t y, int64_t j, int64_t x0, Lanes* s0, Lanes* s1) const {
    const int64_t wp = wq + 2 * kRadius, hp = height + 2 * kRadius, next_row = channels * wq;
    const float* a = feat1 + (b * height + y) * channels * wq + x0;
    const float* r = feat2 + (b * hp + y + j) * channels * wp + x0;
    for (int64_t c = 0; c < channels; ++c, a += wq, r += wp) {
      const Lanes u = load(a), v = load(a + next_row);
      for (int64_t dx = 0; dx < kSide; ++dx) {
        const Lanes f = load(r + dx);
        s0[dx] += u * f;
        s1[dx] += v * f;
      }
    }
  }
};
#pragma GCC pop_options

#ifdef __AVX512BF16__
#include <immintrin.h>
// bfloat16 features with the CPU's bf16 dot product (vdpbf16ps: two channels per instruction, products
// exact, sums in float32). feat1 (B, H, ceil(C / 2), Wq, 2) and feat2 (B, H + 8, ceil(C / 2), Wq + 8, 2)
// hold channel pairs side by side per column (a zero channel pads an odd C).
struct Bf16Rows {
  const uint16_t* feat1;
  const uint16_t* feat2;
  int64_t channels, height, wq;
  static __m512bh at(const uint16_t* p) { return (__m512bh)_mm512_loadu_si512(p); }
  void one(int64_t b, int64_t y, int64_t j, int64_t x0, Lanes* s) const {
    const int64_t pairs_c = (channels + 1) / 2, wp = wq + 2 * kRadius, hp = height + 2 * kRadius;
    const int64_t y0 = y - (y % 2);
    const uint16_t* a = feat1 + ((b * height + y) * pairs_c * wq + x0) * 2;
    const uint16_t* r = feat2 + ((b * hp + y0 + j) * pairs_c * wp + x0) * 2;
    __m512 acc[kSide];
    for (int64_t dx = 0; dx < kSide; ++dx) acc[dx] = _mm512_setzero_ps();
    for (int64_t cp = 0; cp < pairs_c; ++cp, a += 2 * wq, r += 2 * wp) {
      const __m512bh u = at(a);
      for (int64_t dx = 0; dx < kSide; ++dx) acc[dx] = _mm512_dpbf16_ps(acc[dx], u, at(r + 2 * dx));
    }
    for (int64_t dx = 0; dx < kSide; ++dx) s[dx] = (Lanes)acc[dx];
  }
  void both(int64_t b, int64_t y, int64_t j, int64_t x0, Lanes* s0, Lanes* s1) const {
    const int64_t pairs_c = (channels + 1) / 2, wp = wq + 2 * kRadius, hp = height + 2 * kRadius;
    const int64_t next_row = pairs_c * wq * 2;
    const uint16_t* a = feat1 + ((b * height + y) * pairs_c * wq + x0) * 2;
    const uint16_t* r = feat2 + ((b * hp + y + j) * pairs_c * wp + x0) * 2;
    __m512 acc0[kSide], acc1[kSide];
    for (int64_t dx = 0; dx < kSide; ++dx) acc0[dx] = acc1[dx] = _mm512_setzero_ps();
    for (int64_t cp = 0; cp < pairs_c; ++cp, a += 2 * wq, r += 2 * wp) {
      const __m512bh u = at(a), v = at(a + next_row);
      for (int64_t dx = 0; dx < kSide; ++dx) {
        const __m512bh f = at(r + 2 * dx);
        acc0[dx] = _mm512_dpbf16_ps(acc0[dx], u, f);
        acc1[dx] = _mm512_dpbf16_ps(acc1[dx], v, f);
      }
    }
    for (int64_t dx = 0; dx < kSide; ++dx) {
      s0[dx] = (Lanes)acc0[dx];
      s1[dx] = (Lanes)acc1[dx];
    }
  }
};

// bfloat16 map (B, C, H, W), any strides, into dst (B, H + 2 pad, ceil(C / 2), wd, 2) at (y + pad, x + pad).
void pack_pairs(const at::Tensor& map, uint16_t* dst, int64_t pad, int64_t wd) {
  const int64_t b = map.size(0), c = map.size(1), h = map.size(2), w = map.size(3), pairs_c = (c + 1) / 2;
  const int64_t sb = map.stride(0), sc = map.stride(1), sh = map.stride(2), sw = map.stride(3);
  const uint16_t* src = reinterpret_cast<const uint16_t*>(map.data_ptr<at::BFloat16>());
  at::parallel_for(0, b * h, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / h, y = row % h;
      const uint16_t* in = src + s * sb + y * sh;
      uint16_t* out = dst + (s * (h + 2 * pad) + y + pad) * pairs_c * wd * 2 + pad * 2;
      if (sc == 1 && c % 2 == 0 && sw % 2 == 0 && reinterpret_cast<uintptr_t>(in) % 4 == 0) {
        // Channels-last: a pixel's channel pairs are 32-bit words; transpose (W x C/2) words in tiles.
        const uint32_t* in32 = reinterpret_cast<const uint32_t*>(in);
        uint32_t* out32 = reinterpret_cast<uint32_t*>(out);
        const int64_t step = sw / 2;
        constexpr int64_t kTile = 16;
        for (int64_t x0 = 0; x0 < w; x0 += kTile) {
          const int64_t x1 = std::min(w, x0 + kTile);
          for (int64_t p = 0; p < pairs_c; ++p) {
            for (int64_t x = x0; x < x1; ++x) out32[p * wd + x] = in32[x * step + p];
          }
        }
      } else {
        for (int64_t x = 0; x < w; ++x) {
          for (int64_t ch = 0; ch < c; ++ch) out[((ch / 2) * wd + x) * 2 + ch % 2] = in[x * sw + ch * sc];
        }
      }
    }
  });
}
#endif

// Writes map (B, C, H, W) of any float dtype and strides, as float32, into dst (B, H + 2 pad, C, wd) at
// (y + pad, x + pad); the rest of dst is zero already. Reads along whichever of channels or columns is
// contiguous (a channels-last map is transposed per row here, several times faster than a strided copy_).
template <typename T>
void pack_rows(const at::Tensor& map, float* dst, int64_t pad, int64_t wd) {
  const int64_t b = map.size(0), c = map.size(1), h = map.size(2), w = map.size(3);
  const int64_t sb = map.stride(0), sc = map.stride(1), sh = map.stride(2), sw = map.stride(3);
  const T* src = map.data_ptr<T>();
  const bool channels_inner = sc == 1 && sw != 1;
  at::parallel_for(0, b * h, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / h, y = row % h;
      const T* in = src + s * sb + y * sh;
      float* out = dst + ((s * (h + 2 * pad) + y + pad) * c) * wd + pad;
      if (channels_inner) {
        for (int64_t x = 0; x < w; ++x) {
          for (int64_t ch = 0; ch < c; ++ch) out[ch * wd + x] = static_cast<float>(in[x * sw + ch]);
        }
      } else {
        for (int64_t ch = 0; ch < c; ++ch) {
          for (int64_t x = 0; x < w; ++x) out[ch * wd + x] = static_cast<float>(in[ch * sc + x * sw]);
        }
      }
    }
  });
}

void pack(const at::Tensor& map, float* dst, int64_t pad, int64_t wd) {
  switch (map.scalar_type()) {
    case at::kFloat: return pack_rows<float>(map, dst, pad, wd);
    case at::kBFloat16: return pack_rows<at::BFloat16>(map, dst, pad, wd);
    case at::kHalf: return pack_rows<at::Half>(map, dst, pad, wd);
    default: TORCH_CHECK(false, "mmsf_cpu::cost_volume_leaky: features must be float32, bfloat16 or float16, got ",
                         map.scalar_type());
  }
}

at::Tensor cost_volume_leaky(const at::Tensor& feat1, const at::Tensor& feat2, double slope) {
  TORCH_CHECK(feat1.dim() == 4 && feat1.sizes() == feat2.sizes(),
              "mmsf_cpu::cost_volume_leaky needs two equal (B, C, H, W) maps, got ", feat1.sizes(), " and ",
              feat2.sizes());
  TORCH_CHECK(feat1.device().is_cpu() && feat2.device().is_cpu(), "mmsf_cpu::cost_volume_leaky: CPU only");
  const int64_t b = feat1.size(0), c = feat1.size(1), h = feat1.size(2), w = feat1.size(3);
  const int64_t wq = (w + kLanes - 1) / kLanes * kLanes;
  // The volume in feat1's layout (channels-last for a channels-last network).
  const bool channels_last = !feat1.is_contiguous() && feat1.is_contiguous(at::MemoryFormat::ChannelsLast);
  at::Tensor out = at::empty({b, kSide * kSide, h, w},
                             feat1.options().dtype(at::kFloat).memory_format(
                                 channels_last ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous));
#ifdef __AVX512BF16__
  if (feat1.scalar_type() == at::kBFloat16 && feat2.scalar_type() == at::kBFloat16) {
    auto opts16 = feat1.options().dtype(at::kShort).memory_format(at::MemoryFormat::Contiguous);
    const int64_t pairs_c = (c + 1) / 2;
    at::Tensor f1 = at::zeros({b, h, pairs_c, wq, 2}, opts16);
    pack_pairs(feat1, reinterpret_cast<uint16_t*>(f1.data_ptr<int16_t>()), 0, wq);
    at::Tensor f2 = at::zeros({b, h + 2 * kRadius, pairs_c, wq + 2 * kRadius, 2}, opts16);
    pack_pairs(feat2, reinterpret_cast<uint16_t*>(f2.data_ptr<int16_t>()), kRadius, wq + 2 * kRadius);
    const uint16_t* p1 = reinterpret_cast<const uint16_t*>(f1.data_ptr<int16_t>());
    const uint16_t* p2 = reinterpret_cast<const uint16_t*>(f2.data_ptr<int16_t>());
    float* po = out.data_ptr<float>();
    at::parallel_for(0, b * ((h + 1) / 2), 1, [&](int64_t r0, int64_t r1) {
      cost_volume_pairs(Bf16Rows{p1, p2, c, h, wq}, po, channels_last, r0, r1, c, h, w, wq,
                        static_cast<float>(slope));
    });
    return out;
  }
#endif
  auto opts = feat1.options().dtype(at::kFloat).memory_format(at::MemoryFormat::Contiguous);
  // Row-major float32 copies (any input dtype or layout), zero-padded so the inner loops need no bounds.
  at::Tensor f1 = at::zeros({b, h, c, wq}, opts);
  pack(feat1, f1.data_ptr<float>(), 0, wq);
  at::Tensor f2 = at::zeros({b, h + 2 * kRadius, c, wq + 2 * kRadius}, opts);
  pack(feat2, f2.data_ptr<float>(), kRadius, wq + 2 * kRadius);
  const float* p1 = f1.data_ptr<float>();
  const float* p2 = f2.data_ptr<float>();
  float* po = out.data_ptr<float>();
  at::parallel_for(0, b * ((h + 1) / 2), 1, [&](int64_t r0, int64_t r1) {
    cost_volume_pairs(FloatRows{p1, p2, c, h, wq}, po, channels_last, r0, r1, c, h, w, wq,
                      static_cast<float>(slope));
  });
  return out;
}

// values (N, C, H, W) float32, contiguous or channels-last, N a multiple of B; index (B, 4 H W) int64
// target pixels (corner outer, source pixel inner), weight (B, 4 H W) float32; scale (B, 1, H, W)
// float32 or undefined. Sample n goes along the targets of n % B:
//   out[n, c, index[s, k]] += values[n, c, k % HW] * weight[s, k]   (s = n % B, k in increasing order)
// then out[n, c, t] *= scale[s, t]. out in the values' layout.
at::Tensor splat(const at::Tensor& values, const at::Tensor& index, const at::Tensor& weight,
                 const c10::optional<at::Tensor>& scale) {
  TORCH_CHECK(values.dim() == 4 && values.scalar_type() == at::kFloat && values.device().is_cpu(),
              "mmsf_cpu::splat needs float32 CPU values (N, C, H, W), got ", values.sizes(), " ",
              values.scalar_type());
  const int64_t n = values.size(0), c = values.size(1), hw = values.size(2) * values.size(3);
  const int64_t b = index.dim() > 0 ? index.size(0) : 0;
  TORCH_CHECK(b > 0 && n % b == 0 && index.scalar_type() == at::kLong && weight.scalar_type() == at::kFloat &&
                  index.numel() == b * 4 * hw && weight.numel() == b * 4 * hw,
              "mmsf_cpu::splat needs index int64 and weight float32 of (B, 4 H W) with 4 H W = ", 4 * hw,
              " and B dividing ", n, ", got ", index.sizes(), " ", index.scalar_type(), " and ",
              weight.sizes(), " ", weight.scalar_type());
  at::Tensor sc;
  if (scale.has_value() && scale->defined()) {
    TORCH_CHECK(scale->scalar_type() == at::kFloat && scale->numel() == b * hw,
                "mmsf_cpu::splat needs a float32 scale of (B, 1, H, W), got ", scale->sizes());
    sc = scale->contiguous();
  }
  const float* ps = sc.defined() ? sc.data_ptr<float>() : nullptr;
  const at::Tensor idx = index.contiguous(), wt = weight.contiguous();
  const int64_t* pi = idx.data_ptr<int64_t>();
  const float* pw = wt.data_ptr<float>();
  const bool channels_last = values.is_contiguous(at::MemoryFormat::ChannelsLast);
  const at::Tensor v = values.contiguous(channels_last ? at::MemoryFormat::ChannelsLast
                                                       : at::MemoryFormat::Contiguous);
  at::Tensor out = at::empty_like(v);
  const float* pv = v.data_ptr<float>();
  float* po = out.data_ptr<float>();
  // Pixel rows of `width` channels: rows [src, src + hw * width) in, [dst, ...) out (zeroed here).
  // Pixel rows of `width` channels (a compile-time kWidth when it is not 0): rows [src, src + hw stride)
  // in, [dst, ...) out (zeroed here).
  auto add_rows = [&](auto width_tag, const float* __restrict__ src, float* __restrict__ dst, int64_t width,
                      int64_t stride, int64_t s) {
    constexpr int64_t kWidth = decltype(width_tag)::value;
    if constexpr (kWidth != 0) width = kWidth;
    const int64_t* ix = pi + s * 4 * hw;
    const float* ws = pw + s * 4 * hw;
    for (int64_t t = 0; t < hw; ++t) std::memset(dst + t * stride, 0, width * sizeof(float));
    for (int64_t corner = 0; corner < 4; ++corner) {
      for (int64_t p = 0; p < hw; ++p) {
        const float w = ws[corner * hw + p];
        const float* __restrict__ from = src + p * stride;
        float* __restrict__ to = dst + ix[corner * hw + p] * stride;
        for (int64_t ch = 0; ch < width; ++ch) {
          const float product = from[ch] * w;
          to[ch] += product;
        }
      }
    }
    if (ps != nullptr) {
      for (int64_t t = 0; t < hw; ++t) {
        const float f = ps[s * hw + t];
        for (int64_t ch = 0; ch < width; ++ch) dst[t * stride + ch] *= f;
      }
    }
  };
  if (channels_last) {
    // Each task adds one sample's block of channels, contribution by contribution in order.
    const int64_t threads = at::get_num_threads();
    const int64_t kBlock = std::max<int64_t>(16, (c * n / threads + 15) / 16 * 16);
    const int64_t blocks = (c + kBlock - 1) / kBlock;
    at::parallel_for(0, n * blocks, 1, [&](int64_t q0, int64_t q1) {
      for (int64_t q = q0; q < q1; ++q) {
        const int64_t m = q / blocks, c0 = (q % blocks) * kBlock;
        add_rows(std::integral_constant<int64_t, 0>{}, pv + m * hw * c + c0, po + m * hw * c + c0, std::min(kBlock, c - c0), c, m % b);
      }
    });
    return out;
  }
  // Planes, in blocks of kPlanes: transposed into pixel rows of exactly kPlanes (in the cache; one vector
  // per contribution), added as above, transposed back; a scatter straight into the planes is scalar and
  // 2-3x slower.
  constexpr int64_t kPlanes = 8;
  const int64_t blocks = (c + kPlanes - 1) / kPlanes;
  at::parallel_for(0, n * blocks, 1, [&](int64_t q0, int64_t q1) {
    std::vector<float> rows_in(hw * kPlanes, 0.0f), rows_out(hw * kPlanes);
    for (int64_t q = q0; q < q1; ++q) {
      const int64_t m = q / blocks, c0 = (q % blocks) * kPlanes, width = std::min(kPlanes, c - c0);
      const float* src = pv + (m * c + c0) * hw;
      float* dst = po + (m * c + c0) * hw;
      if (width < kPlanes) std::fill(rows_in.begin(), rows_in.end(), 0.0f);
      for (int64_t j = 0; j < width; ++j) {
        for (int64_t p = 0; p < hw; ++p) rows_in[p * kPlanes + j] = src[j * hw + p];
      }
      add_rows(std::integral_constant<int64_t, kPlanes>{}, rows_in.data(), rows_out.data(), kPlanes, kPlanes,
               m % b);
      for (int64_t j = 0; j < width; ++j) {
        for (int64_t p = 0; p < hw; ++p) dst[j * hw + p] = rows_out[p * kPlanes + j];
      }
    }
  });
  return out;
}

// The splat's gradients for its output's gradient grad (B, C, H, W) (splat without scale, N = B):
//   d values[b, c, p] = sum_k weight[b, k HW + p] * grad[b, c, index[b, k HW + p]]  (corners k = 0..3 in turn)
//   d weight[b, k HW + p] = sum_c values[b, c, p] * grad[b, c, index[b, k HW + p]]  (channels in turn)
// the gathers that scatter_add_'s and the product's backward compute; undefined where not wanted. Per
// block of pixels, race-free; grad, values contiguous planes.
std::tuple<at::Tensor, at::Tensor> splat_backward(const at::Tensor& grad, const at::Tensor& values,
                                                  const at::Tensor& index, const at::Tensor& weight,
                                                  bool want_values, bool want_weight) {
  TORCH_CHECK(values.dim() == 4 && values.scalar_type() == at::kFloat && grad.sizes() == values.sizes() &&
                  grad.scalar_type() == at::kFloat && values.device().is_cpu() && grad.device().is_cpu(),
              "mmsf_cpu::splat_backward needs float32 CPU grad and values of one shape (B, C, H, W), got ",
              grad.sizes(), " and ", values.sizes());
  const int64_t b = values.size(0), c = values.size(1), hw = values.size(2) * values.size(3);
  TORCH_CHECK(index.scalar_type() == at::kLong && weight.scalar_type() == at::kFloat &&
                  index.numel() == b * 4 * hw && weight.numel() == b * 4 * hw,
              "mmsf_cpu::splat_backward needs index int64 and weight float32 of (B, 4 H W) = (", b, ", ",
              4 * hw, "), got ", index.sizes(), " and ", weight.sizes());
  const at::Tensor g = grad.contiguous(), v = values.contiguous(), idx = index.contiguous(),
                   wt = weight.contiguous();
  at::Tensor dv = want_values ? at::empty({b, c, values.size(2), values.size(3)}, g.options()) : at::Tensor();
  at::Tensor dw = want_weight ? at::empty({b, 1, 4 * hw}, g.options()) : at::Tensor();
  const float* pg = g.data_ptr<float>();
  const float* pv = v.data_ptr<float>();
  const int64_t* pi = idx.data_ptr<int64_t>();
  const float* pw = wt.data_ptr<float>();
  float* pdv = want_values ? dv.data_ptr<float>() : nullptr;
  float* pdw = want_weight ? dw.data_ptr<float>() : nullptr;
  constexpr int64_t kBlock = 256;
  const int64_t blocks = (hw + kBlock - 1) / kBlock;
  at::parallel_for(0, b * blocks, 1, [&](int64_t q0, int64_t q1) {
    float acc_w[4][kBlock];
    for (int64_t q = q0; q < q1; ++q) {
      const int64_t s = q / blocks, p0 = (q % blocks) * kBlock, len = std::min(kBlock, hw - p0);
      const int64_t* ix[4];
      const float* wk[4];
      for (int k = 0; k < 4; ++k) {
        ix[k] = pi + s * 4 * hw + k * hw + p0;
        wk[k] = pw + s * 4 * hw + k * hw + p0;
        std::fill(acc_w[k], acc_w[k] + len, 0.0f);
      }
      for (int64_t ch = 0; ch < c; ++ch) {
        const float* gc = pg + (s * c + ch) * hw;
        const float* vc = pv + (s * c + ch) * hw + p0;
        float* out = pdv ? pdv + (s * c + ch) * hw + p0 : nullptr;
        for (int64_t i = 0; i < len; ++i) {
          const float g0 = gc[ix[0][i]], g1 = gc[ix[1][i]], g2 = gc[ix[2][i]], g3 = gc[ix[3][i]];
          if (out) {
            float sum = wk[0][i] * g0;
            sum += wk[1][i] * g1;
            sum += wk[2][i] * g2;
            sum += wk[3][i] * g3;
            out[i] = sum;
          }
          if (pdw) {
            acc_w[0][i] += vc[i] * g0;
            acc_w[1][i] += vc[i] * g1;
            acc_w[2][i] += vc[i] * g2;
            acc_w[3][i] += vc[i] * g3;
          }
        }
      }
      if (pdw) {
        for (int k = 0; k < 4; ++k) std::copy(acc_w[k], acc_w[k] + len, pdw + s * 4 * hw + k * hw + p0);
      }
    }
  });
  return {dv, dw};
}

// (B, 1, H, W) float32: 1 where the cosine similarity over channels of float32 a and b (B, C, H, W),
// any layout, dot / (|a| |b| + 1e-8), exceeds threshold, else 0 (the state validity of
// mmsf/models/warping.py). Per image row, the channel sums run over the row's pixels at once.
at::Tensor cosine_above(const at::Tensor& a, const at::Tensor& b, double threshold) {
  TORCH_CHECK(a.dim() == 4 && a.sizes() == b.sizes() && a.scalar_type() == at::kFloat &&
                  b.scalar_type() == at::kFloat && a.device().is_cpu() && b.device().is_cpu(),
              "mmsf_cpu::cosine_above needs two equal float32 CPU maps (B, C, H, W), got ", a.sizes(), " ",
              a.scalar_type(), " and ", b.sizes(), " ", b.scalar_type());
  const int64_t n = a.size(0), c = a.size(1), h = a.size(2), w = a.size(3);
  at::Tensor out = at::empty({n, 1, h, w}, a.options().memory_format(at::MemoryFormat::Contiguous));
  const float* pa = a.data_ptr<float>();
  const float* pb = b.data_ptr<float>();
  float* po = out.data_ptr<float>();
  const auto sa = a.strides(), sb = b.strides();
  const float limit = static_cast<float>(threshold);
  at::parallel_for(0, n * h, 1, [&](int64_t r0, int64_t r1) {
    std::vector<float> dot(w), na(w), nb(w);
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / h, y = row % h;
      std::fill(dot.begin(), dot.end(), 0.0f);
      std::fill(na.begin(), na.end(), 0.0f);
      std::fill(nb.begin(), nb.end(), 0.0f);
      for (int64_t ch = 0; ch < c; ++ch) {
        const float* ra = pa + s * sa[0] + ch * sa[1] + y * sa[2];
        const float* rb = pb + s * sb[0] + ch * sb[1] + y * sb[2];
        for (int64_t x = 0; x < w; ++x) {
          const float u = ra[x * sa[3]], v = rb[x * sb[3]];
          dot[x] += u * v;
          na[x] += u * u;
          nb[x] += v * v;
        }
      }
      float* o = po + row * w;
      for (int64_t x = 0; x < w; ++x) {
        o[x] = dot[x] / (std::sqrt(na[x]) * std::sqrt(nb[x]) + 1e-8f) > limit ? 1.0f : 0.0f;
      }
    }
  });
  return out;
}

// Bilinear backward warping, as F.grid_sample(x, grid, "bilinear", "zeros", align_corners=True) of
// x (N, C, H, W) (float32, bfloat16 or float16, contiguous or channels-last) at pixel coordinates
// coords (N, 2, H, W) float32, the grid normalised as mmsf/models/warping.py does (g = u * 2 / (W - 1) - 1)
// and unnormalised as grid_sample does; times 1 where the bilinear weight of the corners inside the image
// (grid_sample of a ones-map) exceeds inside_threshold, else 0. float32 out, in x's layout.
template <typename T>
void warp_rows(const at::Tensor& x, const float* coords, float* out, bool channels_last, float sx, float sy,
               float inside_threshold) {
  const int64_t n = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3), hw = h * w;
  const T* src = x.data_ptr<T>();
  at::parallel_for(0, n * h, 1, [&](int64_t r0, int64_t r1) {
    std::vector<int64_t> offset(4 * w);
    std::vector<float> weight(4 * w), mask(w);
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / h, y = row % h;
      const float* cx = coords + (s * 2 * h + y) * w;
      const float* cy = cx + hw;
      for (int64_t i = 0; i < w; ++i) {
        const float gx = cx[i] * sx - 1.0f, gy = cy[i] * sy - 1.0f;  // the network's grid
        const float ix = ((gx + 1.0f) / 2.0f) * static_cast<float>(w - 1);  // grid_sample's pixel
        const float iy = ((gy + 1.0f) / 2.0f) * static_cast<float>(h - 1);
        const float x0 = std::floor(ix), y0 = std::floor(iy), x1 = x0 + 1.0f, y1 = y0 + 1.0f;
        const float corner_x[4] = {x0, x1, x0, x1}, corner_y[4] = {y0, y0, y1, y1};
        const float wt[4] = {(x1 - ix) * (y1 - iy), (ix - x0) * (y1 - iy), (x1 - ix) * (iy - y0),
                             (ix - x0) * (iy - y0)};
        float total = 0.0f;
        for (int k = 0; k < 4; ++k) {
          const bool in = corner_x[k] >= 0.0f && corner_x[k] <= static_cast<float>(w - 1) &&
                          corner_y[k] >= 0.0f && corner_y[k] <= static_cast<float>(h - 1);
          weight[k * w + i] = in ? wt[k] : 0.0f;
          offset[k * w + i] = in ? static_cast<int64_t>(corner_y[k]) * w + static_cast<int64_t>(corner_x[k]) : 0;
          total += in ? wt[k] : 0.0f;
        }
        mask[i] = total > inside_threshold ? 1.0f : 0.0f;
      }
      if (channels_last) {
        const T* img = src + s * hw * c;
        for (int64_t i = 0; i < w; ++i) {
          float* o = out + ((s * h + y) * w + i) * c;
          const T* p[4];
          for (int k = 0; k < 4; ++k) p[k] = img + offset[k * w + i] * c;
          const float w0 = weight[i], w1 = weight[w + i], w2 = weight[2 * w + i], w3 = weight[3 * w + i];
          for (int64_t ch = 0; ch < c; ++ch) {
            const float v = static_cast<float>(p[0][ch]) * w0 + static_cast<float>(p[1][ch]) * w1 +
                            static_cast<float>(p[2][ch]) * w2 + static_cast<float>(p[3][ch]) * w3;
            o[ch] = v * mask[i];
          }
        }
      } else {
        for (int64_t ch = 0; ch < c; ++ch) {
          const T* img = src + (s * c + ch) * hw;
          float* o = out + ((s * c + ch) * h + y) * w;
          for (int64_t i = 0; i < w; ++i) {
            const float v = static_cast<float>(img[offset[i]]) * weight[i] +
                            static_cast<float>(img[offset[w + i]]) * weight[w + i] +
                            static_cast<float>(img[offset[2 * w + i]]) * weight[2 * w + i] +
                            static_cast<float>(img[offset[3 * w + i]]) * weight[3 * w + i];
            o[i] = v * mask[i];
          }
        }
      }
    }
  });
}

at::Tensor warp_bilinear(const at::Tensor& x, const at::Tensor& coords, double inside_threshold) {
  TORCH_CHECK(x.dim() == 4 && coords.dim() == 4 && coords.size(0) == x.size(0) && coords.size(1) == 2 &&
                  coords.size(2) == x.size(2) && coords.size(3) == x.size(3) &&
                  coords.scalar_type() == at::kFloat && x.device().is_cpu() && coords.device().is_cpu(),
              "mmsf_cpu::warp_bilinear needs x (N, C, H, W) and float32 coords (N, 2, H, W) on the CPU, got ",
              x.sizes(), " and ", coords.sizes(), " ", coords.scalar_type());
  const int64_t h = x.size(2), w = x.size(3);
  const bool channels_last = !x.is_contiguous() && x.is_contiguous(at::MemoryFormat::ChannelsLast);
  const auto format = channels_last ? at::MemoryFormat::ChannelsLast : at::MemoryFormat::Contiguous;
  const at::Tensor xs = x.contiguous(format), cs = coords.contiguous();
  at::Tensor out = at::empty(x.sizes(), x.options().dtype(at::kFloat).memory_format(format));
  // The grid scale as the network computes it: 2 / (size - 1) in double, stored as float32.
  const float sx = static_cast<float>(2.0 / static_cast<double>(std::max<int64_t>(w - 1, 1)));
  const float sy = static_cast<float>(2.0 / static_cast<double>(std::max<int64_t>(h - 1, 1)));
  const float limit = static_cast<float>(inside_threshold);
  switch (x.scalar_type()) {
    case at::kFloat: warp_rows<float>(xs, cs.data_ptr<float>(), out.data_ptr<float>(), channels_last, sx, sy, limit); break;
    case at::kBFloat16: warp_rows<at::BFloat16>(xs, cs.data_ptr<float>(), out.data_ptr<float>(), channels_last, sx, sy, limit); break;
    case at::kHalf: warp_rows<at::Half>(xs, cs.data_ptr<float>(), out.data_ptr<float>(), channels_last, sx, sy, limit); break;
    default: TORCH_CHECK(false, "mmsf_cpu::warp_bilinear: x must be float32, bfloat16 or float16, got ", x.scalar_type());
  }
  return out;
}

}  // namespace

// The continuous ternary census distance of mmsf/losses/census.py (released losses.py,
// TernaryCensusLoss_OccAware) before its robust penalty, forward and backward, for training: per pixel p
// of gray images g1, g2 (B, 1, H, W) float32 and each of the P x P neighbours q (replicate-padded),
// t = d / sqrt(d^2 + st2) with d = g(q) - g(p), s = (t1 - t2)^2 / ((t1 - t2)^2 + sg), and
// mean(p) = sum_q w(q) s / (sum_q w(q) + 1e-8), w the visibility (B, 1, H, W) of q (1 without one).
// All three maps are taken replicate-padded by r = P / 2 (at::pad), so that no index is clamped; the
// backward adds the padding's gradient to the border pixels it replicates (as the pad's own backward).
struct CensusPadded {
  at::Tensor g1, g2, w;  // (B, H + 2r, W + 2r) contiguous; w undefined = all ones
  int64_t b, h, w_, r, hp, wp;
};

CensusPadded census_pad(const at::Tensor& gray1, const at::Tensor& gray2, const c10::optional<at::Tensor>& visible,
                        int64_t patch) {
  TORCH_CHECK(patch > 0 && patch % 2 == 1, "mmsf_cpu::census: the patch size must be odd, got ", patch);
  TORCH_CHECK(gray1.dim() == 4 && gray1.size(1) == 1 && gray1.sizes() == gray2.sizes() &&
                  gray1.scalar_type() == at::kFloat && gray2.scalar_type() == at::kFloat &&
                  gray1.device().is_cpu() && gray2.device().is_cpu(),
              "mmsf_cpu::census needs two equal float32 CPU images (B, 1, H, W), got ", gray1.sizes(), " ",
              gray1.scalar_type(), " and ", gray2.sizes(), " ", gray2.scalar_type());
  const int64_t r = patch / 2;
  auto pad = [&](const at::Tensor& x) {
    return at::pad(x, {r, r, r, r}, "replicate").reshape({x.size(0), x.size(2) + 2 * r, x.size(3) + 2 * r})
        .contiguous();
  };
  CensusPadded out{pad(gray1), pad(gray2), at::Tensor(), gray1.size(0), gray1.size(2), gray1.size(3), r,
                   gray1.size(2) + 2 * r, gray1.size(3) + 2 * r};
  if (visible.has_value() && visible->defined()) {
    TORCH_CHECK(visible->sizes() == gray1.sizes() && visible->scalar_type() == at::kFloat,
                "mmsf_cpu::census: the visibility must be float32 ", gray1.sizes(), ", got ", visible->sizes(),
                " ", visible->scalar_type());
    out.w = pad(*visible);
  }
  return out;
}

constexpr float kCensusSigmaT2 = static_cast<float>(0.9 * 0.9);  // sigma_t^2 as the torch form rounds it
constexpr float kCensusSigmaG = 0.1f;
constexpr float kCensusEps = 1e-8f;

// One output row's sums over the neighbours: num += w(q) s(p, q), den += w(q), for the row's centre cells c
// (padded rows) and the row stride wp; without weights w = 1.
template <bool kWeighted>
void census_row(const float* __restrict__ c1, const float* __restrict__ c2, const float* __restrict__ cw,
                int64_t w, int64_t wp, int64_t r, float* __restrict__ num, float* __restrict__ den) {
  for (int64_t dy = -r; dy <= r; ++dy) {
    for (int64_t dx = -r; dx <= r; ++dx) {
      const int64_t off = dy * wp + dx;
      const float* __restrict__ q1 = c1 + off;
      const float* __restrict__ q2 = c2 + off;
      for (int64_t x = 0; x < w; ++x) {
        const float a = q1[x] - c1[x], b = q2[x] - c2[x];
        const float d = a / std::sqrt(a * a + kCensusSigmaT2) - b / std::sqrt(b * b + kCensusSigmaT2);
        const float d2 = d * d;
        const float score = d2 / (d2 + kCensusSigmaG);
        if constexpr (kWeighted) {
          num[x] += score * cw[off + x];
          den[x] += cw[off + x];
        } else {
          num[x] += score;
          den[x] += 1.0f;
        }
      }
    }
  }
}

// Returns (mean (B, 1, H, W), norm = sum_q w(q) + 1e-8 (B, 1, H, W)).
std::tuple<at::Tensor, at::Tensor> census_mean(const at::Tensor& gray1, const at::Tensor& gray2,
                                               const c10::optional<at::Tensor>& visible, int64_t patch) {
  const CensusPadded c = census_pad(gray1, gray2, visible, patch);
  const int64_t h = c.h, w = c.w_, r = c.r, wp = c.wp;
  at::Tensor mean = at::empty({c.b, 1, h, w}, gray1.options().memory_format(at::MemoryFormat::Contiguous));
  at::Tensor norm = at::empty_like(mean);
  const float* p1 = c.g1.data_ptr<float>();
  const float* p2 = c.g2.data_ptr<float>();
  const float* pw = c.w.defined() ? c.w.data_ptr<float>() : nullptr;
  float* pm = mean.data_ptr<float>();
  float* pn = norm.data_ptr<float>();
  at::parallel_for(0, c.b * h, 1, [&](int64_t r0, int64_t r1) {
    std::vector<float> num(w), den(w);
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / h, y = row % h;
      const int64_t centre = (s * c.hp + y + r) * wp + r;
      std::fill(num.begin(), num.end(), 0.0f);
      std::fill(den.begin(), den.end(), 0.0f);
      if (pw) {
        census_row<true>(p1 + centre, p2 + centre, pw + centre, w, wp, r, num.data(), den.data());
      } else {
        census_row<false>(p1 + centre, p2 + centre, nullptr, w, wp, r, num.data(), den.data());
      }
      float* m = pm + row * w;
      float* n = pn + row * w;
      for (int64_t x = 0; x < w; ++x) {
        n[x] = den[x] + kCensusEps;
        m[x] = num[x] / n[x];
      }
    }
  });
  return {mean, norm};
}

// The pair (p, q = p + offset)'s share of the gradient, dL/dg(q) of image 1 (e1) and 2 (e2); dL/dg(p) is
// minus it. a, b: g(q) - g(p) of both images; gw: dL/dmean(p) / norm(p) times the weight of q.
inline void census_pair_grad(float a, float b, float gw, float& e1, float& e2) {
  const float ta = a * a + kCensusSigmaT2, tb = b * b + kCensusSigmaT2;
  const float sa = std::sqrt(ta), sb = std::sqrt(tb);
  const float d = a / sa - b / sb;
  const float dd = d * d + kCensusSigmaG;
  const float ds = gw * (2.0f * d * kCensusSigmaG / (dd * dd));  // dL/d(t1 - t2)
  e1 = ds * (kCensusSigmaT2 / (ta * sa));
  e2 = -ds * (kCensusSigmaT2 / (tb * sb));
}

// The pairs starting at one row's pixels (centre cells c, gradient per pixel g): o -= e.
template <bool kWeighted>
void census_starts(const float* __restrict__ c1, const float* __restrict__ c2, const float* __restrict__ cw,
                   const float* __restrict__ g, int64_t w, int64_t wp, int64_t r, float* __restrict__ o1,
                   float* __restrict__ o2) {
  for (int64_t dy = -r; dy <= r; ++dy) {
    for (int64_t dx = -r; dx <= r; ++dx) {
      const int64_t off = dy * wp + dx;
      for (int64_t x = 0; x < w; ++x) {
        float e1, e2;
        census_pair_grad(c1[off + x] - c1[x], c2[off + x] - c2[x], kWeighted ? g[x] * cw[off + x] : g[x], e1,
                         e2);
        o1[x] -= e1;
        o2[x] -= e2;
      }
    }
  }
}

// The pairs ending on the cells xq in [lo, hi) of one padded row q, started at the pixels xq - shift of
// the row with centre cells c and gradient g: o += e.
template <bool kWeighted>
void census_ends(const float* __restrict__ q1, const float* __restrict__ q2, const float* __restrict__ qw,
                 const float* __restrict__ c1, const float* __restrict__ c2, const float* __restrict__ g,
                 int64_t lo, int64_t hi, int64_t shift, float* __restrict__ o1, float* __restrict__ o2) {
  for (int64_t xq = lo; xq < hi; ++xq) {
    const int64_t x = xq - shift;
    float e1, e2;
    census_pair_grad(q1[xq] - c1[x], q2[xq] - c2[x], kWeighted ? g[x] * qw[xq] : g[x], e1, e2);
    o1[xq] += e1;
    o2[xq] += e2;
  }
}

// Gradients of census_mean's mean for grad (B, 1, H, W): (d gray1, d gray2), undefined where not wanted.
// Race-free and in a fixed order: every padded cell gathers the pairs that end on it, every pixel the pairs
// that start at it; then each image's padding is folded onto the border pixels it replicates.
std::tuple<at::Tensor, at::Tensor> census_mean_backward(const at::Tensor& grad, const at::Tensor& gray1,
                                                        const at::Tensor& gray2,
                                                        const c10::optional<at::Tensor>& visible,
                                                        const at::Tensor& norm, int64_t patch, bool want1,
                                                        bool want2) {
  const CensusPadded c = census_pad(gray1, gray2, visible, patch);
  const int64_t h = c.h, w = c.w_, r = c.r, hp = c.hp, wp = c.wp;
  TORCH_CHECK(grad.sizes() == gray1.sizes() && norm.sizes() == gray1.sizes(),
              "mmsf_cpu::census_mean_backward: grad and norm must be ", gray1.sizes());
  const at::Tensor gn = (grad.to(at::kFloat) / norm).contiguous();  // dL/dmean / norm per pixel
  at::Tensor end1 = at::zeros({c.b, hp, wp}, gray1.options());  // sums of the pairs ending on each cell
  at::Tensor end2 = at::zeros({c.b, hp, wp}, gray1.options());
  at::Tensor start1 = at::zeros({c.b, 1, h, w}, gray1.options());  // sums of the pairs starting at p
  at::Tensor start2 = at::zeros({c.b, 1, h, w}, gray1.options());
  const float* p1 = c.g1.data_ptr<float>();
  const float* p2 = c.g2.data_ptr<float>();
  const float* pw = c.w.defined() ? c.w.data_ptr<float>() : nullptr;
  const float* pg = gn.data_ptr<float>();
  float* pe1 = end1.data_ptr<float>();
  float* pe2 = end2.data_ptr<float>();
  float* ps1 = start1.data_ptr<float>();
  float* ps2 = start2.data_ptr<float>();
  at::parallel_for(0, c.b * h, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / h, y = row % h;
      const int64_t centre = (s * hp + y + r) * wp + r;
      if (pw) {
        census_starts<true>(p1 + centre, p2 + centre, pw + centre, pg + row * w, w, wp, r, ps1 + row * w,
                            ps2 + row * w);
      } else {
        census_starts<false>(p1 + centre, p2 + centre, nullptr, pg + row * w, w, wp, r, ps1 + row * w,
                             ps2 + row * w);
      }
    }
  });
  at::parallel_for(0, c.b * hp, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t s = row / hp, yq = row % hp;
      for (int64_t dy = -r; dy <= r; ++dy) {
        const int64_t y = yq - r - dy;  // the pairs' start row
        if (y < 0 || y >= h) continue;
        const int64_t centre = (s * hp + y + r) * wp + r;
        for (int64_t dx = -r; dx <= r; ++dx) {
          // cells xq whose start column xq - r - dx lies inside the image
          const int64_t lo = r + dx, hi = w + r + dx, shift = r + dx;
          if (pw) {
            census_ends<true>(p1 + row * wp, p2 + row * wp, pw + row * wp, p1 + centre, p2 + centre,
                              pg + (s * h + y) * w, lo, hi, shift, pe1 + row * wp, pe2 + row * wp);
          } else {
            census_ends<false>(p1 + row * wp, p2 + row * wp, nullptr, p1 + centre, p2 + centre,
                               pg + (s * h + y) * w, lo, hi, shift, pe1 + row * wp, pe2 + row * wp);
          }
        }
      }
    }
  });
  // Fold: pixel (y, x) receives its own cell and the padding cells replicating it, after its start sums.
  auto fold = [&](const float* ends, float* starts) {
    at::parallel_for(0, c.b, 1, [&](int64_t b0, int64_t b1) {
      for (int64_t s = b0; s < b1; ++s) {
        const float* e = ends + s * hp * wp;
        float* out = starts + s * h * w;
        for (int64_t yq = 0; yq < hp; ++yq) {
          const int64_t y = std::min(std::max(yq - r, int64_t{0}), h - 1);
          for (int64_t xq = 0; xq < wp; ++xq) {
            const int64_t x = std::min(std::max(xq - r, int64_t{0}), w - 1);
            out[y * w + x] += e[yq * wp + xq];
          }
        }
      }
    });
  };
  if (want1) fold(pe1, ps1);
  if (want2) fold(pe2, ps2);
  return {want1 ? start1 : at::Tensor(), want2 ? start2 : at::Tensor()};
}

TORCH_LIBRARY(mmsf_cpu, m) {
  m.def("cost_volume_leaky(Tensor feat1, Tensor feat2, float slope) -> Tensor");
  m.def("splat(Tensor values, Tensor index, Tensor weight, Tensor? scale) -> Tensor");
  m.def("cosine_above(Tensor a, Tensor b, float threshold) -> Tensor");
  m.def("warp_bilinear(Tensor x, Tensor coords, float inside_threshold) -> Tensor");
  m.def("splat_backward(Tensor grad, Tensor values, Tensor index, Tensor weight, bool want_values, "
        "bool want_weight) -> (Tensor, Tensor)");
  m.def("census_mean(Tensor gray1, Tensor gray2, Tensor? visible, int patch) -> (Tensor, Tensor)");
  m.def("census_mean_backward(Tensor grad, Tensor gray1, Tensor gray2, Tensor? visible, Tensor norm, int patch, "
        "bool want1, bool want2) -> (Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(mmsf_cpu, CPU, m) {
  m.impl("cost_volume_leaky", &cost_volume_leaky);
  m.impl("splat", &splat);
  m.impl("cosine_above", &cosine_above);
  m.impl("warp_bilinear", &warp_bilinear);
  m.impl("splat_backward", &splat_backward);
  m.impl("census_mean", &census_mean);
  m.impl("census_mean_backward", &census_mean_backward);
}
