// DualGuard's sample filter on the CPU: one XLA FFI call per rollout step.
//
// For each sample it reads V and its node gradient from the value table by trilinear
// interpolation (theta periodic), and where V <= threshold replaces the sampled control
// with the kinematic bicycle's u*_safe (Eq. 9); the arithmetic follows
// dualguard.grid.GridField.lookup_parts and dualguard.dynamics.KinematicBicycle.
// dualguard/native.py builds this file and tests/test_native_filter.py keeps it equal to
// the XLA lookup.
//
// The table is a GridField's: shape (n0, n1, n2 + 1, 4), C order, channels
// (V, dV/dx, dV/dy, dV/dtheta), the first heading repeated after the last. So the two
// headings of a cell are 8 contiguous floats, and a cell is 4 such rows.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <string>
#include <utility>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

inline float clampf(float v, float lo, float hi) { return std::min(std::max(v, lo), hi); }

// The bilinear weights of a cell's corners (00, 01, 10, 11) in (x, y) at fractions f0, f1.
struct CornerWeights {
  float w00, w01, w10, w11;
  CornerWeights(float f0, float f1)
      : w00((1 - f0) * (1 - f1)), w01((1 - f0) * f1), w10(f0 * (1 - f1)), w11(f0 * f1) {}
};

// Interpolates the 4 channels of the cell starting at `c` with fractions f0, f1, f2.
inline void interpolate(const float* c, int64_t s0, int64_t s1, float f0, float f1, float f2, float out[4]) {
  const CornerWeights w(f0, f1);
  const float w00 = w.w00, w01 = w.w01, w10 = w.w10, w11 = w.w11;
#if defined(__AVX2__) && defined(__FMA__)
  __m256 acc = _mm256_mul_ps(_mm256_set1_ps(w00), _mm256_loadu_ps(c));
  acc = _mm256_fmadd_ps(_mm256_set1_ps(w01), _mm256_loadu_ps(c + s1), acc);
  acc = _mm256_fmadd_ps(_mm256_set1_ps(w10), _mm256_loadu_ps(c + s0), acc);
  acc = _mm256_fmadd_ps(_mm256_set1_ps(w11), _mm256_loadu_ps(c + s0 + s1), acc);
  acc = _mm256_mul_ps(acc, _mm256_setr_ps(1 - f2, 1 - f2, 1 - f2, 1 - f2, f2, f2, f2, f2));
  _mm_storeu_ps(out, _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1)));
#else
  for (int ch = 0; ch < 4; ++ch) {
    const float lower = w00 * c[ch] + w01 * c[s1 + ch] + w10 * c[s0 + ch] + w11 * c[s0 + s1 + ch];
    const float upper = w00 * c[4 + ch] + w01 * c[s1 + 4 + ch] + w10 * c[s0 + 4 + ch] + w11 * c[s0 + s1 + 4 + ch];
    out[ch] = (1 - f2) * lower + f2 * upper;
  }
#endif
}

// The grid of a GridField's table, from the call's attributes.
struct Grid {
  float lo0, lo1, lo2, inv0, inv1, inv2;
  int64_t n0, n1, n2;
  float tol, outside;
  int64_t s0() const { return n1 * s1(); }
  int64_t s1() const { return (n2 + 1) * 4; }
};

// Checks the table against its grid and the state arrays against each other.
ffi::Error Check(const char* name, const Grid& g, size_t table_size, size_t k, std::initializer_list<size_t> sizes) {
  if (g.n0 < 2 || g.n1 < 2 || g.n2 < 1 || static_cast<int64_t>(table_size) != g.n0 * g.s0()) {
    return ffi::Error::InvalidArgument(std::string(name) + ": the value table does not match its grid");
  }
  if (g.n0 * g.s0() > INT32_MAX) {
    return ffi::Error::InvalidArgument(std::string(name) + ": the value table has more than 2^31 floats");
  }
  for (size_t n : sizes) {
    if (n != k) return ffi::Error::InvalidArgument(std::string(name) + ": its input arrays differ in size");
  }
  return ffi::Error::Success();
}

// Chunks of samples: every sample's cell first (a loop without branches, which the
// compiler vectorises), then its rows prefetched, so the chunk's loads overlap, then
// the interpolation.
constexpr size_t kChunk = 64;

struct Cells {
  int32_t cell[kChunk], inside[kChunk];
  float f0[kChunk], f1[kChunk], f2[kChunk];
};

// The cells of samples [start, start + m) and their fractions; their rows prefetched.
inline void Locate(const Grid& g, const float* T, const float* X, const float* Y, const float* TH, size_t start,
                   size_t m, Cells& c) {
  const float tol = g.tol, n2f = float(g.n2), hi0 = g.n0 - 1.0f + tol, hi1 = g.n1 - 1.0f + tol;
  const float m0 = float(g.n0 - 2), m1 = float(g.n1 - 2), m2 = float(g.n2 - 1), inv_n2 = 1.0f / n2f;
  const int64_t s0 = g.s0(), s1 = g.s1();
  const int32_t t0 = int32_t(s0), t1 = int32_t(s1);
  for (size_t j = 0; j < m; ++j) {
    const size_t i = start + j;
    const float p0 = (X[i] - g.lo0) * g.inv0, p1 = (Y[i] - g.lo1) * g.inv1;
    float p2 = (TH[i] - g.lo2) * g.inv2;
    const bool finite_heading = std::fabs(p2) < 1e30f;  // NaN/inf count as outside
    p2 = finite_heading ? p2 : 0.f;
    p2 = p2 - n2f * std::floor(p2 * inv_n2);
    const bool in = finite_heading & (p0 >= -tol) & (p0 <= hi0) & (p1 >= -tol) & (p1 <= hi1);
    // Clamped indices stay inside the table: the cell is read for every sample and
    // the outside value selected after.
    const float i0 = in ? clampf(std::floor(p0), 0.f, m0) : 0.f;
    const float i1 = in ? clampf(std::floor(p1), 0.f, m1) : 0.f;
    const float i2 = clampf(std::floor(p2), 0.f, m2);
    c.cell[j] = int32_t(i0) * t0 + int32_t(i1) * t1 + int32_t(i2) * 4;
    c.f0[j] = clampf(p0 - i0, 0.f, 1.f);
    c.f1[j] = clampf(p1 - i1, 0.f, 1.f);
    c.f2[j] = clampf(p2 - i2, 0.f, 1.f);
    c.inside[j] = in;
  }
  for (size_t j = 0; j < m; ++j) {
    const char* row = reinterpret_cast<const char*>(T + c.cell[j]);
    __builtin_prefetch(row);
    __builtin_prefetch(row + 4 * s1);
    __builtin_prefetch(row + 4 * s0);
    __builtin_prefetch(row + 4 * (s0 + s1));
  }
}

// Calls visit(cells, j, i) for every sample i, at position j of its chunk's cells.
template <typename Visit>
inline void ForEachSample(const Grid& g, const float* T, const float* X, const float* Y, const float* TH, size_t k,
                          Visit visit) {
  Cells c;
  for (size_t start = 0; start < k; start += kChunk) {
    const size_t m = std::min(kChunk, k - start);
    Locate(g, T, X, Y, TH, start, m, c);
    for (size_t j = 0; j < m; ++j) visit(c, j, start + j);
  }
}

ffi::Error SampleFilter(ffi::Buffer<ffi::F32> table, ffi::Buffer<ffi::F32> px, ffi::Buffer<ffi::F32> py,
                        ffi::Buffer<ffi::F32> pth, ffi::Buffer<ffi::F32> speed, ffi::Buffer<ffi::F32> steer,
                        float lo0, float lo1, float lo2, float inv0, float inv1, float inv2, int64_t n0,
                        int64_t n1, int64_t n2, float edge_tolerance, float outside, float threshold,
                        float v_lo, float v_hi,
                        float steer_lo, float steer_hi, float tan_lo, float tan_hi, float wheelbase,
                        ffi::ResultBuffer<ffi::F32> speed_out, ffi::ResultBuffer<ffi::F32> steer_out,
                        ffi::ResultBuffer<ffi::PRED> filtered_out) {
  const Grid g{lo0, lo1, lo2, inv0, inv1, inv2, n0, n1, n2, edge_tolerance, outside};
  const size_t k = px.element_count();
  ffi::Error checked = Check("sample filter", g, table.element_count(), k,
                             {py.element_count(), pth.element_count(), speed.element_count(), steer.element_count()});
  if (checked.failure()) return checked;
  const float* T = table.typed_data();
  const float *X = px.typed_data(), *Y = py.typed_data(), *TH = pth.typed_data();
  const float *U0 = speed.typed_data(), *U1 = steer.typed_data();
  float *O0 = speed_out->typed_data(), *O1 = steer_out->typed_data();
  bool* F = filtered_out->typed_data();
  const int64_t s0 = g.s0(), s1 = g.s1();
  ForEachSample(g, T, X, Y, TH, k, [&](const Cells& c, size_t j, size_t i) {
    float a[4];
    interpolate(T + c.cell[j], s0, s1, c.f0[j], c.f1[j], c.f2[j], a);
    const float v = c.inside[j] ? a[0] : outside;
    const bool filtered = v <= threshold;
    float u0 = U0[i], u1 = U1[i];
    if (filtered) {
      const float gx = c.inside[j] ? a[1] : 0.f, gy = c.inside[j] ? a[2] : 0.f, gth = c.inside[j] ? a[3] : 0.f;
      // grad . f = V (gx cos + gy sin + gth tan(delta) / L) + grad . d
      u1 = gth >= 0 ? steer_hi : steer_lo;
      const float turn = (gth >= 0 ? gth * tan_hi : gth * tan_lo) / wheelbase;
      const float bracket = gx * std::cos(TH[i]) + gy * std::sin(TH[i]) + turn;
      u0 = bracket >= 0 ? v_hi : v_lo;
    }
    O0[i] = u0;
    O1[i] = u1;
    F[i] = filtered;
  });
  return ffi::Error::Success();
}

// V alone (the BRT and Shield costs' read): channel 0 of the cell's 8 corners.
ffi::Error ValueLookup(ffi::Buffer<ffi::F32> table, ffi::Buffer<ffi::F32> px, ffi::Buffer<ffi::F32> py,
                       ffi::Buffer<ffi::F32> pth, float lo0, float lo1, float lo2, float inv0, float inv1,
                       float inv2, int64_t n0, int64_t n1, int64_t n2, float edge_tolerance, float outside,
                       ffi::ResultBuffer<ffi::F32> value_out) {
  const Grid g{lo0, lo1, lo2, inv0, inv1, inv2, n0, n1, n2, edge_tolerance, outside};
  const size_t k = px.element_count();
  ffi::Error checked = Check("value lookup", g, table.element_count(), k, {py.element_count(), pth.element_count()});
  if (checked.failure()) return checked;
  const float* T = table.typed_data();
  const float *X = px.typed_data(), *Y = py.typed_data(), *TH = pth.typed_data();
  float* V = value_out->typed_data();
  const int64_t s0 = g.s0(), s1 = g.s1();
  ForEachSample(g, T, X, Y, TH, k, [&](const Cells& c, size_t j, size_t i) {
    const float* r = T + c.cell[j];
    const CornerWeights w(c.f0[j], c.f1[j]);
    const float f2 = c.f2[j];
    const float lower = w.w00 * r[0] + w.w01 * r[s1] + w.w10 * r[s0] + w.w11 * r[s0 + s1];
    const float upper = w.w00 * r[4] + w.w01 * r[s1 + 4] + w.w10 * r[s0 + 4] + w.w11 * r[s0 + s1 + 4];
    V[i] = c.inside[j] ? (1 - f2) * lower + f2 * upper : outside;
  });
  return ffi::Error::Success();
}

// The attributes of Grid (dualguard.native._grid_attributes), after a binding's arguments.
template <typename Binding>
auto GridAttributes(Binding binding) {
  return std::move(binding).template Attr<float>("lo0")
      .template Attr<float>("lo1")
      .template Attr<float>("lo2")
      .template Attr<float>("inv0")
      .template Attr<float>("inv1")
      .template Attr<float>("inv2")
      .template Attr<int64_t>("n0")
      .template Attr<int64_t>("n1")
      .template Attr<int64_t>("n2")
      .template Attr<float>("edge_tolerance")
      .template Attr<float>("outside");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DualguardSampleFilter, SampleFilter,
                              GridAttributes(ffi::Ffi::Bind()
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // table
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // x
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // y
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // theta
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // speed
                                                 .Arg<ffi::Buffer<ffi::F32>>())  // steering
                                  .Attr<float>("threshold")
                                  .Attr<float>("v_lo")
                                  .Attr<float>("v_hi")
                                  .Attr<float>("steer_lo")
                                  .Attr<float>("steer_hi")
                                  .Attr<float>("tan_lo")
                                  .Attr<float>("tan_hi")
                                  .Attr<float>("wheelbase")
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(DualguardValueLookup, ValueLookup,
                              GridAttributes(ffi::Ffi::Bind()
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // table
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // x
                                                 .Arg<ffi::Buffer<ffi::F32>>()   // y
                                                 .Arg<ffi::Buffer<ffi::F32>>())  // theta
                                  .Ret<ffi::Buffer<ffi::F32>>());
