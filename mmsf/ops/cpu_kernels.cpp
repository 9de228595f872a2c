// CPU inference kernels of the network's two non-convolution hot spots, built on first use by
// mmsf/ops/cpu_kernels.py (torch.utils.cpp_extension, -O3 -march=native) and registered as the torch
// operators mmsf_cpu::cost_volume_leaky and mmsf_cpu::splat. Inference only: no autograd formulas.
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
#include <cstring>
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

// feat1 (B, C, H, Wq) with Wq a multiple of kLanes; feat2 zero-padded (B, C, H + 8, Wq + 8), its
// pixel (y, x) at (y + 4, x + 4). out (B, 81, H, W): channel dy * 9 + dx pairs (y, x) with (y + dy - 4,
// x + dx - 4). Per output row and block of kLanes columns, the 9 column shifts of one row shift are
// accumulated in registers over all channels.
#pragma GCC push_options
#pragma GCC optimize("fp-contract=fast")
void cost_volume_rows(const float* feat1, const float* feat2, float* out, int64_t b0, int64_t b1,
                      int64_t channels, int64_t height, int64_t width, int64_t wq, float slope) {
  const float channels_f = static_cast<float>(channels);  // the mean divides, as torch.mean
  const int64_t wp = wq + 2 * kRadius, hp = height + 2 * kRadius;
  for (int64_t row = b0; row < b1; ++row) {
    const int64_t b = row / height, y = row % height;
    for (int64_t x0 = 0; x0 < wq; x0 += kLanes) {
      const int64_t lanes = std::min(kLanes, width - x0);
      for (int64_t dy = 0; dy < kSide; ++dy) {
        Lanes acc[kSide] = {};
        for (int64_t c = 0; c < channels; ++c) {
          const Lanes a = load(feat1 + ((b * channels + c) * height + y) * wq + x0);
          const float* r = feat2 + ((b * channels + c) * hp + y + dy) * wp + x0;
          for (int64_t dx = 0; dx < kSide; ++dx) acc[dx] += a * load(r + dx);
        }
        for (int64_t dx = 0; dx < kSide; ++dx) {
          float* o = out + ((b * kSide * kSide + dy * kSide + dx) * height + y) * width + x0;
          for (int64_t i = 0; i < lanes; ++i) {
            const float v = acc[dx][i] / channels_f;
            o[i] = v >= 0.0f ? v : v * slope;
          }
        }
      }
    }
  }
}
#pragma GCC pop_options

at::Tensor cost_volume_leaky(const at::Tensor& feat1, const at::Tensor& feat2, double slope) {
  TORCH_CHECK(feat1.dim() == 4 && feat1.sizes() == feat2.sizes(),
              "mmsf_cpu::cost_volume_leaky needs two equal (B, C, H, W) maps, got ", feat1.sizes(), " and ",
              feat2.sizes());
  TORCH_CHECK(feat1.device().is_cpu() && feat2.device().is_cpu(), "mmsf_cpu::cost_volume_leaky: CPU only");
  const int64_t b = feat1.size(0), c = feat1.size(1), h = feat1.size(2), w = feat1.size(3);
  const int64_t wq = (w + kLanes - 1) / kLanes * kLanes;
  auto opts = feat1.options().dtype(at::kFloat).memory_format(at::MemoryFormat::Contiguous);
  // Planar float32 copies (any input dtype or layout), zero-padded so the inner loops need no bounds.
  at::Tensor f1 = at::zeros({b, c, h, wq}, opts);
  f1.narrow(3, 0, w).copy_(feat1);
  at::Tensor f2 = at::zeros({b, c, h + 2 * kRadius, wq + 2 * kRadius}, opts);
  f2.narrow(2, kRadius, h).narrow(3, kRadius, w).copy_(feat2);
  at::Tensor out = at::empty({b, kSide * kSide, h, w}, opts);
  const float* p1 = f1.data_ptr<float>();
  const float* p2 = f2.data_ptr<float>();
  float* po = out.data_ptr<float>();
  at::parallel_for(0, b * h, 1, [&](int64_t r0, int64_t r1) {
    cost_volume_rows(p1, p2, po, r0, r1, c, h, w, wq, static_cast<float>(slope));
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
  auto add_rows = [&](const float* __restrict__ src, float* __restrict__ dst, int64_t width, int64_t stride,
                      int64_t s) {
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
        add_rows(pv + m * hw * c + c0, po + m * hw * c + c0, std::min(kBlock, c - c0), c, m % b);
      }
    });
    return out;
  }
  // Planes, in blocks of kPlanes: transposed into pixel rows (in the cache), added as above, transposed
  // back; a scatter straight into the planes is scalar and 2-3x slower.
  constexpr int64_t kPlanes = 8;
  const int64_t blocks = (c + kPlanes - 1) / kPlanes;
  at::parallel_for(0, n * blocks, 1, [&](int64_t q0, int64_t q1) {
    std::vector<float> rows_in(hw * kPlanes), rows_out(hw * kPlanes);
    for (int64_t q = q0; q < q1; ++q) {
      const int64_t m = q / blocks, c0 = (q % blocks) * kPlanes, width = std::min(kPlanes, c - c0);
      const float* src = pv + (m * c + c0) * hw;
      float* dst = po + (m * c + c0) * hw;
      for (int64_t p = 0; p < hw; ++p) {
        for (int64_t j = 0; j < width; ++j) rows_in[p * kPlanes + j] = src[j * hw + p];
      }
      add_rows(rows_in.data(), rows_out.data(), width, kPlanes, m % b);
      for (int64_t j = 0; j < width; ++j) {
        for (int64_t p = 0; p < hw; ++p) dst[j * hw + p] = rows_out[p * kPlanes + j];
      }
    }
  });
  return out;
}

}  // namespace

TORCH_LIBRARY(mmsf_cpu, m) {
  m.def("cost_volume_leaky(Tensor feat1, Tensor feat2, float slope) -> Tensor");
  m.def("splat(Tensor values, Tensor index, Tensor weight, Tensor? scale) -> Tensor");
}

TORCH_LIBRARY_IMPL(mmsf_cpu, CPU, m) {
  m.impl("cost_volume_leaky", &cost_volume_leaky);
  m.impl("splat", &splat);
}
