// Semi-global matching on the CPU (sand_jax/sgm.py, sand_jax/sgm_cpu.py): the path recursion as
// an XLA FFI custom call, and plain C functions called through ctypes for the rest of the
// pipeline: the cost (the negative descriptor dot product, the groups' normalisation, the
// contrast it is divided by and its check) and MC-CNN's refinement (the left-right labels and
// interpolation, subpixel enhancement, the "bilateral" filter), each the operations of the
// NumPy code in sgm.py that the tests hold it to.
//
// The recursion is the one of sand_jax/sgm.py's docstring (Hirschmueller's, with MC-CNN's
// image-adaptive penalties), computed with the same operations in the same order per path as
// the lax.scan path there: best = min(min(L[d], m + P2), min(L[d-1] + P1, L[d+1] + P1)),
// L' = (C + best) - m. Only the order in which the paths are summed differs: the paths are
// split into two sweeps, one down the image (the rightward path and every path with dy = +1)
// and one up (the leftward path and every path with dy = -1), which run at the same time on
// two threads, each summing its paths into a row buffer; the two row sums are added once per
// row, so the result does not depend on which thread gets there first (a + b == b + a).
// Each path's contribution is scaled by 1 / n (n = 4 or 8, a power of two: exact) before it
// is summed, so that the mean of costs near the float range does not overflow.
//
// Path costs are float32 (costs +inf where impossible) or, for integer costs, int16 / int32
// (the input dtype's maximum marks an impossible disparity; the Python side checks that every
// intermediate fits, see sgm_cpu.integer_bounds). With integer costs and integer penalties
// every step is exact, so the result equals the float64 recursion.
//
// Why two sweeps: memory, not arithmetic, bounds this on a CPU (a 376x1248x128 volume is
// 229 MiB); each sweep reads the cost once and every output voxel is written once by the first
// sweep to reach its row and read-modified-written once by the second.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <exception>
#include <limits>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>

#include <sys/mman.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Asks Linux to back the 2 MiB-aligned interior of a large buffer with transparent huge pages
// before its first write (where THP is in "madvise" mode): a fresh 229 MiB volume otherwise
// takes about 58,000 page faults, a third of an SGM call's time at KITTI size. Advice only:
// where the kernel refuses it nothing changes.
void AdviseHugePages(void* data, size_t bytes) {
#ifdef MADV_HUGEPAGE
  constexpr uintptr_t kHuge = uintptr_t{1} << 21;
  const uintptr_t begin = (reinterpret_cast<uintptr_t>(data) + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t end = (reinterpret_cast<uintptr_t>(data) + bytes) & ~(kHuge - 1);
  if (end > begin) madvise(reinterpret_cast<void*>(begin), end - begin, MADV_HUGEPAGE);
#endif
}

constexpr int kVecBytes = 32;  // one AVX2 register; GCC splits it where the target is narrower
constexpr float kEdgeGradient = 10.0f;  // sgm.EDGE_GRADIENT
constexpr int64_t kPrefetch = 4;         // pixels ahead whose costs are prefetched

template <typename T>
struct Vec {
  typedef T type __attribute__((vector_size(kVecBytes)));
  static constexpr int kLanes = kVecBytes / sizeof(T);
};

template <typename T>
inline typename Vec<T>::type Load(const T* p) {
  typename Vec<T>::type v;
  std::memcpy(&v, p, kVecBytes);
  return v;
}

template <typename T>
inline void Store(T* p, typename Vec<T>::type v) {
  std::memcpy(p, &v, kVecBytes);
}

template <typename V>
inline V VMin(V a, V b) {
  return a < b ? a : b;
}

template <typename T>
struct Kind;
template <>
struct Kind<float> {
  using Acc = float;
  static constexpr bool kInt = false;
};
template <>
struct Kind<int16_t> {
  using Acc = int32_t;
  static constexpr bool kInt = true;
};
template <>
struct Kind<int32_t> {
  using Acc = int32_t;
  static constexpr bool kInt = true;
};

// Penalty classes of MC-CNN's rule: both gradients below tau, neither of the other two, both
// above tau (divisors 1, q1, q1 q2).
enum { kLow = 0, kMid = 1, kHigh = 2 };

template <typename T>
struct Penalties {
  T p1[3], p1s[3], p2[3];  // P1, P1 / slant, P2 per class
  T big;                    // the value of an impossible disparity (int paths; +inf for float)
};

struct Direction {
  int dy, dx, k;  // k: the index of its gradients in gl / gr
};

struct Geometry {
  int64_t h, w, nd, dp;  // dp: nd rounded up to whole vectors
  int sign;              // -1: the match of x at d is x - d (left view), +1: x + d
  bool shear;            // the input is the left view's volume, read as the right view's
  int n_paths;
};

// One row of path costs: ``pad`` lanes on both sides of ``dp`` values, so that the loads at
// d - 1 and d + 1 stay inside the buffer; the pads hold ``big`` and are never written.
template <typename T>
struct Rows {
  std::vector<T> data;
  int64_t stride, pad;
  Rows(int64_t n, int64_t dp, T big) : stride(dp + 2 * Vec<T>::kLanes), pad(Vec<T>::kLanes) {
    data.assign(static_cast<size_t>(n * stride), big);
  }
  T* at(int64_t i) { return data.data() + i * stride + pad; }
};

template <typename T>
inline T HorizontalMin(const T* v, int64_t dp) {
  using V = typename Vec<T>::type;
  constexpr int n = Vec<T>::kLanes;
  V m = Load(v);
  for (int64_t d = n; d < dp; d += n) m = VMin(m, Load(v + d));
  T r = m[0];
  for (int l = 1; l < n; ++l) r = m[l] < r ? m[l] : r;
  return r;
}

// One step of the recursion for one pixel and path: prev (the predecessor's path costs),
// c (this pixel's costs), the per-disparity penalties from d - 1 (ql), from d + 1 (qu) and P2.
template <typename T>
inline void Step(const T* __restrict c, const T* __restrict prev, const T* __restrict ql,
                 const T* __restrict qu, const T* __restrict q2, T* __restrict cur, int64_t dp, T big) {
  using V = typename Vec<T>::type;
  constexpr int n = Vec<T>::kLanes;
  const T m = HorizontalMin(prev, dp);
  for (int64_t d = 0; d < dp; d += n) {
    V best = VMin(VMin(Load(prev + d), m + Load(q2 + d)),
                  VMin(Load(prev + d - 1) + Load(ql + d), Load(prev + d + 1) + Load(qu + d)));
    V out = (Load(c + d) + best) - m;
    if constexpr (Kind<T>::kInt) out = VMin(out, V{} + big);  // impossible stays big
    Store(cur + d, out);
  }
}

// Per-row merge of the two sweeps' row sums into the output, and the argmin.
class Merger {
 public:
  Merger(const Geometry& g, float* out, int32_t* argmin, int groups, float scale, int64_t impossible_sum)
      : g_(g), out_(out), argmin_(argmin), groups_(groups), scale_(scale), impossible_(impossible_sum),
        locks_(new std::mutex[g.h]), count_(g.h, 0) {}

  template <typename Acc>
  void Row(int64_t y, const Acc* acc) {
    std::lock_guard<std::mutex> lock(locks_[y]);
    const bool last = ++count_[y] == groups_;
    const int64_t w = g_.w, nd = g_.nd, dp = g_.dp;
    float* out = out_ + y * w * nd;
    if (!last) {  // the first sweep here: its sum, as it is (int: the bits of an int32)
      for (int64_t x = 0; x < w; ++x) {
        if constexpr (std::is_same_v<Acc, float>) {
          std::memcpy(out + x * nd, acc + x * dp, nd * sizeof(float));
        } else {
          std::memcpy(out + x * nd, acc + x * dp, nd * sizeof(int32_t));
        }
      }
      return;
    }
    for (int64_t x = 0; x < w; ++x) {
      float* o = out + x * nd;
      const Acc* a = acc + x * dp;
      if constexpr (std::is_same_v<Acc, float>) {
        if (groups_ > 1) {
          for (int64_t d = 0; d < nd; ++d) o[d] = o[d] + a[d];
        } else {
          for (int64_t d = 0; d < nd; ++d) o[d] = a[d];
        }
      } else {
        int32_t* oi = reinterpret_cast<int32_t*>(o);
        for (int64_t d = 0; d < nd; ++d) {
          const int32_t t = groups_ > 1 ? oi[d] + a[d] : a[d];
          o[d] = t >= impossible_ ? std::numeric_limits<float>::infinity() : static_cast<float>(t) * scale_;
        }
      }
      argmin_[y * w + x] = ArgMin(o, nd);
    }
  }

 private:
  // np.argmin's answer: the first index of the smallest value (lane-wise first minima, then
  // the smallest value and among its lanes the smallest index).
  static int32_t ArgMin(const float* v, int64_t nd) {
    constexpr int n = Vec<float>::kLanes;
    int64_t d = 0;
    float best = std::numeric_limits<float>::infinity();
    int32_t arg = 0;
    if (nd >= n) {
      using V = Vec<float>::type;
      using I = Vec<int32_t>::type;
      V bv = Load(v);
      I bi, cur;
      for (int l = 0; l < n; ++l) bi[l] = cur[l] = l;
      for (d = n; d + n <= nd; d += n) {
        cur = cur + n;
        V x = Load(v + d);
        auto better = x < bv;
        bv = better ? x : bv;
        bi = better ? cur : bi;
      }
      best = bv[0];
      arg = bi[0];
      for (int l = 1; l < n; ++l) {
        if (bv[l] < best || (bv[l] == best && bi[l] < arg)) {
          best = bv[l];
          arg = bi[l];
        }
      }
    }
    for (; d < nd; ++d) {
      if (v[d] < best) {
        best = v[d];
        arg = static_cast<int32_t>(d);
      }
    }
    return arg;
  }

  Geometry g_;
  float* out_;
  int32_t* argmin_;
  int groups_;
  float scale_;
  int64_t impossible_;
  std::unique_ptr<std::mutex[]> locks_;
  std::vector<int> count_;
};

// The previous row's path costs of one vertical or diagonal path, updated in place: ptr[x]
// holds pixel x's block (the previous row's until x is done in this row, then this row's), and
// the blocks rotate instead of being copied. Where the predecessor x - dx is done earlier in
// the row (``carry``), its previous-row block is kept aside (last_old) when it is replaced.
template <typename T>
struct Column {
  Rows<T> blocks;
  std::vector<T*> ptr;
  T* free;
  T* last_old = nullptr;
  bool carry;
  Column(int64_t w, int64_t dp, T big, bool carry_) : blocks(w + 2, dp, big), ptr(w), carry(carry_) {
    for (int64_t x = 0; x < w; ++x) ptr[x] = blocks.at(x);
    free = blocks.at(w);
    spare_ = blocks.at(w + 1);
  }
  // Pixel x's new block is ``cur`` (== free): the old one becomes free, or, where the next
  // pixel still needs it, last_old (and the last_old just consumed becomes free).
  // The last pixel's previous-row block is needed by no one once a row is done.
  void NewRow() {
    if (last_old != nullptr) spare_ = last_old;
    last_old = nullptr;
  }
  void Advance(int64_t x, T* cur) {
    T* old = ptr[x];
    ptr[x] = cur;
    if (carry) {
      free = last_old != nullptr ? last_old : spare_;
      spare_ = last_old != nullptr ? spare_ : nullptr;
      last_old = old;
    } else {
      free = old;
    }
  }

 private:
  T* spare_;
};

// The paths of one sweep (down: rows top to bottom, columns left to right; up: the reverse).
template <typename T, typename In>
class Sweep {
 public:
  using Acc = typename Kind<T>::Acc;

  Sweep(const Geometry& g, const In* cost, const float* gl, const float* gr, float tau, const Penalties<T>& pen,
        std::vector<Direction> dirs, int order, float scale)
      : g_(g), cost_(cost), gl_(gl), gr_(gr), tau_(tau), pen_(pen), dirs_(std::move(dirs)), order_(order),
        scale_(scale), hrows_(2, g.dp, BigOf(pen)),
        acc_(static_cast<size_t>(g.w * g.dp)) {
    const int64_t span = g.w + g.dp;
    for (const Direction& d : dirs_) {
      if (d.dy != 0) columns_.emplace_back(new Column<T>(g.w, g.dp, BigOf(pen), d.dx == order));
      tables_.emplace_back(static_cast<size_t>(6 * span));
    }
    mid_.resize(static_cast<size_t>(3 * span));
    for (int64_t j = 0; j < span; ++j) {
      mid_[j] = pen_.p1[kMid];
      mid_[span + j] = pen_.p1s[kMid];
      mid_[2 * span + j] = pen_.p2[kMid];
    }
  }

  void Run(Merger& merger) {
    const int64_t h = g_.h, w = g_.w, dp = g_.dp;
    // float costs already padded to whole vectors are read in place; others are converted (the
    // integer maximum to big, the right view's shear, the padding) a row at a time into rowbuf_.
    const bool direct = std::is_same_v<T, In> && !Kind<T>::kInt && !g_.shear && g_.nd == dp;
    if (!direct) rowbuf_.assign(static_cast<size_t>(w * dp), Big());
    for (int64_t step = 0; step < h; ++step) {
      const int64_t y = order_ > 0 ? step : h - 1 - step;
      BuildTables(y);
      if (!direct) FillRow(y);
      for (auto& col : columns_) col->NewRow();
      for (int64_t xs = 0; xs < w; ++xs) {
        const int64_t x = order_ > 0 ? xs : w - 1 - xs;
        const T* c;
        if (direct) {
          c = reinterpret_cast<const T*>(cost_) + (y * w + x) * dp;
          // The cost streams from memory once per sweep: ask for a pixel a few ahead.
          const int64_t ahead = x + kPrefetch * order_;
          if (ahead >= 0 && ahead < w) {
            const char* next = reinterpret_cast<const char*>(c + (ahead - x) * dp);
            for (int64_t b = 0; b < dp * static_cast<int64_t>(sizeof(T)); b += 64) __builtin_prefetch(next + b);
          }
        } else {
          c = rowbuf_.data() + x * dp;
        }
        Acc* acc = acc_.data() + x * dp;
        bool first = true;
        size_t v = 0;
        for (size_t i = 0; i < dirs_.size(); ++i) {
          const Direction& d = dirs_[i];
          T* cur;
          const T* prev = nullptr;
          Column<T>* col = nullptr;
          if (d.dy == 0) {
            cur = hrows_.at(xs & 1);
            if (xs > 0) prev = hrows_.at((xs + 1) & 1);
          } else {
            col = columns_[v++].get();
            cur = col->free;
            const int64_t px = x - d.dx;
            if (step > 0 && px >= 0 && px < w) prev = col->carry ? col->last_old : col->ptr[px];
          }
          if (prev == nullptr) {  // a path starts here: L = C
            std::memcpy(cur, c, dp * sizeof(T));
          } else {
            const T *ql, *qu, *q2;
            Pointers(i, d, y, x, &ql, &qu, &q2);
            Step(c, prev, ql, qu, q2, cur, dp, pen_.big);
          }
          if (col != nullptr) col->Advance(x, cur);
          Accumulate(cur, acc, first);
          first = false;
        }
      }
      merger.Row(y, acc_.data());
    }
  }

 private:
  // The path cost of an impossible disparity: +inf, or big for integer paths.
  static T BigOf(const Penalties<T>& pen) {
    if constexpr (Kind<T>::kInt) return pen.big;
    return std::numeric_limits<T>::infinity();
  }

  // Row y's costs as the recursion reads them, pixel x at rowbuf_[x * dp]: converted, padded
  // with big past nd and, for the right view, sheared. The shear C_R(y, x, d) = C_L(y, x + d, d)
  // is written walking the input in order (x + d, d), so that it is read once, sequentially;
  // the entries it never writes (x + d >= w, d >= nd) keep the big that Run put there.
  void FillRow(int64_t y) {
    const int64_t w = g_.w, nd = g_.nd, dp = g_.dp;
    const In* row = cost_ + y * w * nd;
    T* buf = rowbuf_.data();
    if (!g_.shear) {
      for (int64_t x = 0; x < w; ++x)
        for (int64_t d = 0; d < nd; ++d) buf[x * dp + d] = Convert(row[x * nd + d]);
      return;
    }
    for (int64_t xs = 0; xs < w; ++xs) {
      const In* src = row + xs * nd;
      const int64_t n_ok = std::min(nd, xs + 1);
      T* dst = buf + xs * dp;  // (x, d) = (xs - d, d) lies at dst - d dp + d
      for (int64_t d = 0; d < n_ok; ++d) dst[d * (1 - dp)] = Convert(src[d]);
    }
  }

  T Big() const { return BigOf(pen_); }

  T Convert(In v) const {
    if constexpr (Kind<T>::kInt) {
      return v == std::numeric_limits<In>::max() ? pen_.big : static_cast<T>(v);
    } else {
      return static_cast<T>(v);
    }
  }

  // The per-disparity penalty rows of every path of this sweep for row y: for a pixel whose
  // own gradient is below tau, the class is low where the match's gradient is below tau and
  // mid elsewhere; above tau, high or mid; at tau, mid. Indexed by j = base(x) + d with the
  // match x' = x + sign d laid out so that consecutive d are consecutive j.
  void BuildTables(int64_t y) {
    const int64_t w = g_.w, span = w + g_.dp;
    for (size_t i = 0; i < dirs_.size(); ++i) {
      const float* grow = gr_ + (static_cast<int64_t>(dirs_[i].k) * g_.h + y) * w;
      T* t = tables_[i].data();
      for (int64_t j = 0; j < span; ++j) {
        const int64_t xm = g_.sign < 0 ? w - 1 - j : j;
        const float g2 = (xm >= 0 && xm < w) ? grow[xm] : kEdgeGradient;
        const bool low = g2 < tau_, high = g2 > tau_;
        t[j] = low ? pen_.p1[kLow] : pen_.p1[kMid];
        t[span + j] = low ? pen_.p1s[kLow] : pen_.p1s[kMid];
        t[2 * span + j] = low ? pen_.p2[kLow] : pen_.p2[kMid];
        t[3 * span + j] = high ? pen_.p1[kHigh] : pen_.p1[kMid];
        t[4 * span + j] = high ? pen_.p1s[kHigh] : pen_.p1s[kMid];
        t[5 * span + j] = high ? pen_.p2[kHigh] : pen_.p2[kMid];
      }
    }
  }

  void Pointers(size_t i, const Direction& d, int64_t y, int64_t x, const T** ql, const T** qu,
                const T** q2) const {
    const int64_t w = g_.w, span = w + g_.dp;
    const float g1 = gl_[(static_cast<int64_t>(d.k) * g_.h + y) * w + x];
    const T* base = g1 < tau_ ? tables_[i].data() : g1 > tau_ ? tables_[i].data() + 3 * span : mid_.data();
    const int64_t j = g_.sign < 0 ? w - 1 - x : x;
    const T* p1 = base + j;
    const T* p1s = base + span + j;
    *q2 = base + 2 * span + j;
    // The slant: disparity growing along a downward path (from d - 1) or an upward one (from d + 1).
    *ql = d.dy == 1 ? p1s : p1;
    *qu = d.dy == -1 ? p1s : p1;
  }

  void Accumulate(const T* cur, Acc* acc, bool first) const {
    const int64_t dp = g_.dp;
    if constexpr (Kind<T>::kInt) {
      if (first) {
        for (int64_t d = 0; d < dp; ++d) acc[d] = static_cast<Acc>(cur[d]);
      } else {
        for (int64_t d = 0; d < dp; ++d) acc[d] += static_cast<Acc>(cur[d]);
      }
    } else {
      const float s = scale_;
      if (first) {
        for (int64_t d = 0; d < dp; ++d) acc[d] = cur[d] * s;
      } else {
        for (int64_t d = 0; d < dp; ++d) acc[d] = acc[d] + cur[d] * s;
      }
    }
  }

  Geometry g_;
  const In* cost_;
  const float* gl_;
  const float* gr_;
  float tau_;
  Penalties<T> pen_;
  std::vector<Direction> dirs_;
  int order_;
  float scale_;
  Rows<T> hrows_;
  std::vector<T> rowbuf_;
  std::vector<std::unique_ptr<Column<T>>> columns_;
  std::vector<std::vector<T>> tables_;
  std::vector<T> mid_;
  std::vector<Acc> acc_;
};

template <typename T>
Penalties<T> MakePenalties(const float* p, int n_paths) {
  // The same float32 operations as sgm._penalties and sgm._step: P / div, then P1 / slant.
  const float p1 = p[0], p2 = p[1], q1 = p[3], q2 = p[4], slant = p[5];
  const float div[3] = {1.0f, q1, q1 * q2};
  Penalties<T> out;
  for (int k = 0; k < 3; ++k) {
    const float a = p1 / div[k], b = p2 / div[k], s = a / slant;
    if constexpr (Kind<T>::kInt) {
      out.p1[k] = static_cast<T>(std::lrint(a));
      out.p2[k] = static_cast<T>(std::lrint(b));
      out.p1s[k] = static_cast<T>(std::lrint(s));
    } else {
      out.p1[k] = a;
      out.p2[k] = b;
      out.p1s[k] = s;
    }
  }
  if constexpr (Kind<T>::kInt) {
    T pmax = 0;
    for (int k = 0; k < 3; ++k) pmax = std::max({pmax, out.p1[k], out.p1s[k], out.p2[k]});
    // big + big + P1 must fit in T (c + best for an impossible voxel) and n_paths big in the
    // int32 sums (sgm_cpu.integer_big, which the Python side checks the costs against).
    const int64_t fit = (static_cast<int64_t>(std::numeric_limits<T>::max()) - pmax) / 2;
    out.big = static_cast<T>(std::min<int64_t>(fit, std::numeric_limits<int32_t>::max() / n_paths));
  } else {
    out.big = std::numeric_limits<T>::infinity();
  }
  return out;
}

template <typename T, typename In>
ffi::Error Run(const Geometry& g, const In* cost, const float* gl, const float* gr, const float* p,
               const std::vector<Direction>& dirs, int64_t threads, float* out, int32_t* argmin) {
  const Penalties<T> pen = MakePenalties<T>(p, g.n_paths);
  const float scale = 1.0f / static_cast<float>(g.n_paths);
  std::vector<Direction> down, up;
  for (const Direction& d : dirs) {
    if (d.dy == 1 || (d.dy == 0 && d.dx == 1)) {
      (d.dy == 0 ? down.insert(down.begin(), d) : down.insert(down.end(), d));
    } else {
      (d.dy == 0 ? up.insert(up.begin(), d) : up.insert(up.end(), d));
    }
  }
  const int groups = (down.empty() ? 0 : 1) + (up.empty() ? 0 : 1);
  const int64_t impossible = static_cast<int64_t>(pen.big) * g.n_paths;
  Merger merger(g, out, argmin, groups, scale, impossible);
  std::string error;
  std::mutex error_mu;
  auto run = [&](std::vector<Direction>* group, int order) {
    try {
      Sweep<T, In> sweep(g, cost, gl, gr, p[2], pen, *group, order, scale);
      sweep.Run(merger);
    } catch (const std::exception& e) {
      std::lock_guard<std::mutex> lock(error_mu);
      error = e.what();
    }
  };
  if (threads >= 2 && groups == 2) {
    std::thread other(run, &down, 1);
    run(&up, -1);
    other.join();
  } else {
    if (!down.empty()) run(&down, 1);
    if (!up.empty()) run(&up, -1);
  }
  if (!error.empty()) return ffi::Error(ffi::ErrorCode::kResourceExhausted, "sand_sgm_paths: " + error);
  return ffi::Error::Success();
}

ffi::Error Paths(ffi::AnyBuffer cost, ffi::Buffer<ffi::F32> gl, ffi::Buffer<ffi::F32> gr,
                 ffi::Buffer<ffi::F32> p, ffi::Result<ffi::Buffer<ffi::F32>> out,
                 ffi::Result<ffi::Buffer<ffi::S32>> argmin, ffi::Span<const int64_t> dirs, int64_t sign,
                 int64_t shear, int64_t threads) {
  auto dims = cost.dimensions();
  if (dims.size() != 3) return ffi::Error::InvalidArgument("sand_sgm_paths: cost must be (H, W, D)");
  if (dirs.size() % 2 != 0 || dirs.size() == 0) return ffi::Error::InvalidArgument("sand_sgm_paths: bad directions");
  const int n_paths = static_cast<int>(dirs.size() / 2);
  auto same = [&](ffi::Span<const int64_t> g) {
    return g.size() == 3 && g[0] == n_paths && g[1] == dims[0] && g[2] == dims[1];
  };
  if (!same(gl.dimensions()) || !same(gr.dimensions()) || p.element_count() != 6) {
    return ffi::Error::InvalidArgument("sand_sgm_paths: gradients must be (R, H, W) and p (6,)");
  }
  std::vector<Direction> list;
  int horizontal[2] = {0, 0};
  for (int k = 0; k < n_paths; ++k) {
    const int dy = static_cast<int>(dirs[2 * k]), dx = static_cast<int>(dirs[2 * k + 1]);
    if (std::abs(dy) > 1 || std::abs(dx) > 1 || (dy == 0 && dx == 0)) {
      return ffi::Error::InvalidArgument("sand_sgm_paths: directions must be unit steps");
    }
    if (dy == 0 && ++horizontal[dx > 0] > 1) return ffi::Error::InvalidArgument("sand_sgm_paths: repeated direction");
    list.push_back({dy, dx, k});
  }
  Geometry g;
  g.h = dims[0];
  g.w = dims[1];
  g.nd = dims[2];
  g.sign = sign < 0 ? -1 : 1;
  g.shear = shear != 0;
  g.n_paths = n_paths;
  const float* glp = gl.typed_data();
  const float* grp = gr.typed_data();
  const float* pp = p.typed_data();
  float* o = out->typed_data();
  int32_t* a = argmin->typed_data();
  AdviseHugePages(o, out->size_bytes());
  switch (cost.element_type()) {
    case ffi::DataType::F32:
      g.dp = (g.nd + Vec<float>::kLanes - 1) / Vec<float>::kLanes * Vec<float>::kLanes;
      return Run<float, float>(g, reinterpret_cast<const float*>(cost.untyped_data()), glp, grp, pp, list, threads, o, a);
    case ffi::DataType::S16:
      g.dp = (g.nd + Vec<int16_t>::kLanes - 1) / Vec<int16_t>::kLanes * Vec<int16_t>::kLanes;
      return Run<int16_t, int16_t>(g, reinterpret_cast<const int16_t*>(cost.untyped_data()), glp, grp, pp, list,
                                   threads, o, a);
    case ffi::DataType::S32:
      g.dp = (g.nd + Vec<int32_t>::kLanes - 1) / Vec<int32_t>::kLanes * Vec<int32_t>::kLanes;
      return Run<int32_t, int32_t>(g, reinterpret_cast<const int32_t*>(cost.untyped_data()), glp, grp, pp, list,
                                   threads, o, a);
    default:
      return ffi::Error::InvalidArgument("sand_sgm_paths: cost must be float32, int16 or int32");
  }
}

// Four doubles (the bilateral filter's float64 sums).
typedef double D4 __attribute__((vector_size(32)));
typedef int64_t I4 __attribute__((vector_size(32)));
inline D4 Load4(const double* p) {
  D4 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
inline void Store4(double* p, D4 v) { std::memcpy(p, &v, sizeof(v)); }
inline D4 Abs4(D4 v) {  // |v|: the sign bit cleared, as std::fabs (NaN stays NaN)
  return reinterpret_cast<D4>(reinterpret_cast<I4>(v) & (I4{} + 0x7fffffffffffffffLL));
}

template <typename F>
void ParallelRows(int64_t h, int64_t threads, F&& body) {
  threads = std::max<int64_t>(1, std::min(threads, h));
  if (threads == 1) {
    body(0, h);
    return;
  }
  std::vector<std::thread> pool;
  const int64_t chunk = (h + threads - 1) / threads;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t lo = t * chunk, hi = std::min(h, lo + chunk);
    if (lo < hi) pool.emplace_back([&body, lo, hi] { body(lo, hi); });
  }
  body(0, std::min(h, chunk));
  for (auto& t : pool) t.join();
}

// One descriptor's channel groups, each scaled to unit length (sand_jax.normalize_groups: the
// sum of squares in float32, then g / sqrt(sum + 1e-12)); v, o: c floats.
inline void NormalizeGroups(const float* v, float* o, const int64_t* sizes, int64_t groups) {
  int64_t start = 0;
  for (int64_t g = 0; g < groups; ++g) {
    // Whole vectors first (lane sums, then the lanes in order), then the rest one by one:
    // GCC leaves the scalar loops unvectorised (a chain of adds, a division per channel).
    using V = Vec<float>::type;
    constexpr int n = Vec<float>::kLanes;
    const int64_t end = start + sizes[g];
    int64_t k = start;
    V lanes = {};
    for (; k + n <= end; k += n) {
      const V x = Load(v + k);
      lanes = lanes + x * x;
    }
    float sum = 0.0f;
    for (int i = 0; i < n; ++i) sum += lanes[i];
    for (; k < end; ++k) sum += v[k] * v[k];
    const float norm = std::sqrt(sum + 1e-12f);
    const V nv = V{} + norm;
    k = start;
    for (; k + n <= end; k += n) Store(o + k, Load(v + k) / nv);
    for (; k < end; ++k) o[k] = v[k] / norm;
    start = end;
  }
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(SandSgmPaths, Paths,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<ffi::Span<const int64_t>>("dirs")
                                  .Attr<int64_t>("sign")
                                  .Attr<int64_t>("shear")
                                  .Attr<int64_t>("threads"));

// One pass over a float32 cost volume for sgm's input check: out[0] = 1 where a value is NaN or
// -inf, out[1] = the number of pixels (rows of nd values) without a finite value, out[2] = 1
// where a finite value's magnitude exceeds ``bound``. Returns 0.
// The right view's disparities read from a left aggregated volume (StereoSGBM's left-right
// check): out[y, x'] = the first d with the smallest vol[y, x' + d, d] over x' + d < w, as
// np.argmin over sand_jax.stereo.right_view_cost(vol) (its +inf past the edge never wins,
// and d = 0 is always inside). vol: (h, w, nd) float32; out: (h, w) int32. Returns 0.
extern "C" int sand_sgm_right_argmin(const float* vol, int64_t h, int64_t w, int64_t nd, int32_t* out,
                                     int64_t threads) {
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    std::vector<float> best(static_cast<size_t>(w));
    for (int64_t y = y0; y < y1; ++y) {
      const float* row = vol + y * w * nd;
      int32_t* o = out + y * w;
      // Walking the left pixels in order reads the volume once, front to back; each left pixel
      // x offers d to the right pixel x - d.
      std::fill(best.begin(), best.end(), std::numeric_limits<float>::infinity());
      std::fill(o, o + w, 0);
      for (int64_t x = 0; x < w; ++x) {
        const float* v = row + x * nd;
        const int64_t top = std::min<int64_t>(nd, x + 1);
        for (int64_t d = 0; d < top; ++d) {
          const int64_t xr = x - d;
          // Candidates of xr arrive in increasing d, so a strict < keeps the first minimum;
          // the first candidate (d = 0) is always taken, even if it is +inf or NaN.
          if (v[d] < best[xr] || d == 0) {
            best[xr] = v[d];
            o[xr] = static_cast<int32_t>(d);
          }
        }
      }
    }
  });
  return 0;
}

// AdviseHugePages for a buffer allocated in Python (sgm_cpu.aligned_empty). Returns 0.
extern "C" int sand_sgm_advise_huge_pages(void* data, int64_t bytes) {
  AdviseHugePages(data, static_cast<size_t>(bytes));
  return 0;
}

// With divisor != 1 every value is first divided by it in place (float32, as NumPy's c /= s),
// so a rescaled volume is checked in the same pass.
extern "C" int sand_sgm_check_cost(float* c, int64_t pixels, int64_t nd, double bound, double divisor,
                                   int64_t* out, int64_t threads) {
  const float div = static_cast<float>(divisor);
  std::mutex mu;
  out[0] = out[1] = out[2] = 0;
  const float b = static_cast<float>(bound), top = std::numeric_limits<float>::max();
  const float neg_inf = -std::numeric_limits<float>::infinity();
  ParallelRows(pixels, threads, [&](int64_t p0, int64_t p1) {
    int64_t bad = 0, empty = 0, beyond = 0;
    for (int64_t i = p0; i < p1; ++i) {
      float* v = c + i * nd;
      if (div != 1.0f) {  // whole vectors explicitly (GCC leaves the loop scalar)
        using V = Vec<float>::type;
        constexpr int n = Vec<float>::kLanes;
        const V dv = V{} + div;
        int64_t d = 0;
        for (; d + n <= nd; d += n) Store(v + d, Load(v + d) / dv);
        for (; d < nd; ++d) v[d] = v[d] / div;
      }
      int finite = 0, odd = 0, big = 0;
      for (int64_t d = 0; d < nd; ++d) {
        const float a = std::fabs(v[d]);
        odd |= (v[d] != v[d]) | (v[d] == neg_inf);
        finite |= a <= top;
        big |= (a > b) & (a <= top);
      }
      bad |= odd;
      empty += !finite;
      beyond |= big;
    }
    std::lock_guard<std::mutex> lock(mu);
    out[0] |= bad;
    out[1] += empty;
    out[2] |= beyond;
  });
  return 0;
}

// Every channel group of every descriptor scaled to unit length, as sand_jax.normalize_groups
// computes it per group (the sum of squares in float32, then g / sqrt(sum + 1e-12)); the sum's
// order differs from XLA's reduction, so results agree to float32 rounding, not bit for bit.
// f, out: (pixels, c) float32; sizes: the groups' channel counts (adding up to c). Returns 0.
extern "C" int sand_sgm_normalize_groups(const float* f, int64_t pixels, int64_t c, const int64_t* sizes,
                                         int64_t groups, float* out, int64_t threads) {
  ParallelRows(pixels, threads, [&](int64_t p0, int64_t p1) {
    for (int64_t i = p0; i < p1; ++i) {
      const float* v = f + i * c;
      float* o = out + i * c;
      NormalizeGroups(v, o, sizes, groups);
    }
  });
  return 0;
}

// MC-CNN's "bilateral" filter (sgm.bilateral_filter) in float32: per pixel, in the NumPy loop's
// order (window rows, then columns), total += (ok ? q : 0) * k and weight += (ok ? k : 0) over
// the (2r + 1)^2 offsets, ok meaning |q - d| < threshold; out = total / weight. The sums stay in
// registers for 8 pixels at a time across the whole window (no accumulator traffic per
// offset), and the image is read through a copy padded with NaN, which is never within the
// threshold: offsets outside the image add 0, as in the NumPy loop, without a bounds test.
// Float32 sums of float32 values: within float32 rounding of the float64 NumPy loop.
// d: (h, w) float32; kernel: the (2r + 1)^2 spatial weights, row-major. Returns 0.
extern "C" int sand_sgm_bilateral(const float* d, int64_t h, int64_t w, const float* kernel, int64_t r,
                                  double threshold, float* out, int64_t threads) {
  using V = Vec<float>::type;
  constexpr int n = Vec<float>::kLanes;
  const int64_t wv = (w + n - 1) / n * n;      // columns computed (whole vectors)
  const int64_t wp = wv + 2 * r;               // padded row length
  const float nan = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> padded(static_cast<size_t>((h + 2 * r) * wp), nan);
  for (int64_t y = 0; y < h; ++y) std::memcpy(&padded[(y + r) * wp + r], d + y * w, sizeof(float) * w);
  const V t = V{} + static_cast<float>(threshold);
  const V zero = {};
  const int64_t side = 2 * r + 1;
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    float tail[n];
    for (int64_t y = y0; y < y1; ++y) {
      const float* centre_row = &padded[(y + r) * wp + r];
      for (int64_t x = 0; x < wv; x += n) {
        const V c = Load(centre_row + x);
        V total = {}, weight = {};
        for (int64_t dy = 0; dy < side; ++dy) {
          const float* q_row = &padded[(y + dy) * wp + x];  // q at column x + dx - r
          const float* k_row = kernel + dy * side;
          for (int64_t dx = 0; dx < side; ++dx) {
            const V q = Load(q_row + dx);
            const V diff = q - c;
            const V mag = reinterpret_cast<V>(reinterpret_cast<Vec<int32_t>::type>(diff) &
                                              (Vec<int32_t>::type{} + 0x7fffffff));
            const auto ok = mag < t;  // false for NaN (outside the image)
            const V k = V{} + k_row[dx];
            total = total + (ok ? q : zero) * k;
            weight = weight + (ok ? k : zero);
          }
        }
        const V v = total / weight;  // the centre always counts (NaN where it is NaN)
        if (x + n <= w) {
          Store(out + y * w + x, v);
        } else {
          Store(tail, v);
          std::memcpy(out + y * w + x, tail, sizeof(float) * (w - x));
        }
      }
    }
  });
  return 0;
}

// The negative dot-product cost of normalised features, C(y, x, d) = -(sum_c f1(y, x, c)
// f2(y, x - d, c)) / groups, +inf where x - d < 0; summed channel by channel in float32.
// f1, f2: (H, W, C) float32; out: (H, W, D). Returns 0.
// With census1 / census2 ((h, w) census bit masks, census_bits of them, from
// sand_sgm_census_bits) the census is one more group: its cosine, (n - 2 Hamming) / n (what
// the dot product of the +-1 channels of sgm.census_features, normalised, gives up to
// float32 rounding), is added to each voxel's sum before the division by groups (which counts
// it). c may be 0 (the census alone).
// With sizes (the groups' channel counts, n_sizes of them) the features are raw and each
// descriptor is group-normalised here first (NormalizeGroups, the same operations as
// sand_sgm_normalize_groups), a row or a pixel at a time: no normalised copies of the maps.
extern "C" int sand_sgm_dot_cost(const float* f1, const float* f2, int64_t h, int64_t w, int64_t c, int64_t nd,
                                 double groups, float* out, int64_t threads, const int64_t* sizes,
                                 int64_t n_sizes, const uint64_t* census1, const uint64_t* census2,
                                 int64_t census_bits) {
  using V = Vec<float>::type;
  constexpr int n = Vec<float>::kLanes;
  // Disparities per block, in eight registers: eight independent sums keep both adders busy
  // (four left them waiting on the add latency); each voxel is still summed channel by channel.
  constexpr int kBlock = 8 * n;
  const int64_t dp = (nd + kBlock - 1) / kBlock * kBlock;
  const int64_t span = w + dp;
  const float g = static_cast<float>(groups);
  float cosine[65];  // the census group's cosine at each Hamming distance (a division saved per voxel)
  for (int64_t k = 0; k <= std::min<int64_t>(census_bits, 64); ++k)
    cosine[k] = static_cast<float>(census_bits - 2 * k) / static_cast<float>(census_bits);
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    std::vector<float> rev(static_cast<size_t>(c * span));  // rev[ch][j] = f2(y, w - 1 - j, ch), 0 past the edge
    std::vector<float> acc(static_cast<size_t>(dp)), unit(static_cast<size_t>(c)), own(static_cast<size_t>(c));
    for (int64_t y = y0; y < y1; ++y) {
      std::fill(rev.begin(), rev.end(), 0.0f);
      const float* r2 = f2 + y * w * c;
      for (int64_t x = 0; x < w; ++x) {
        const float* q = r2 + x * c;
        if (sizes) {
          NormalizeGroups(q, unit.data(), sizes, n_sizes);
          q = unit.data();
        }
        for (int64_t ch = 0; ch < c; ++ch) rev[ch * span + (w - 1 - x)] = q[ch];
      }
      for (int64_t x = 0; x < w; ++x) {
        const float* a = f1 + (y * w + x) * c;
        if (sizes) {
          NormalizeGroups(a, own.data(), sizes, n_sizes);
          a = own.data();
        }
        const float* b0 = rev.data() + (w - 1 - x);  // f2(y, x - d, ch) = b0[ch * span + d]
        const int64_t n_ok = std::min(nd, x + 1);
        for (int64_t d0 = 0; d0 < n_ok; d0 += kBlock) {  // the blocks holding a possible disparity
          V s[8] = {};
          for (int64_t ch = 0; ch < c; ++ch) {
            const float* b = b0 + ch * span + d0;
            const V sv = V{} + a[ch];
            for (int i = 0; i < 8; ++i) s[i] = s[i] + sv * Load(b + i * n);
          }
          for (int i = 0; i < 8; ++i) Store(acc.data() + d0 + i * n, s[i]);
        }
        if (census1) {  // one more group: the census' cosine, (n - 2 Hamming) / n, from a table
          const uint64_t bits = census1[y * w + x];
          const uint64_t* other = census2 + y * w + x;  // other[-d]: the match at x - d
          for (int64_t d = 0; d < n_ok; ++d) acc[d] = acc[d] + cosine[__builtin_popcountll(bits ^ other[-d])];
        }
        float* o = out + (y * w + x) * nd;
        // Whole vectors, explicitly: GCC leaves this loop scalar (a division per voxel).
        const V gv = V{} + g;
        int64_t d = 0;
        for (; d + n <= n_ok; d += n) Store(o + d, -(Load(acc.data() + d) / gv));
        for (; d < n_ok; ++d) o[d] = -(acc[d] / g);
        for (; d < nd; ++d) o[d] = std::numeric_limits<float>::infinity();
      }
    }
  });
  return 0;
}

// MC-CNN's left-right labels (sgm.lr_outliers) of integer disparities: for left pixel x with
// d = dl(x), 0 (match) where x - d >= 0 and |d - dr(x - d)| <= 1; else, where x - d >= 0, 2
// (mismatch) when some d' has x - d' >= 0 and |d' - dr(x - d')| <= 1, else 1 (occlusion).
// "Some d'" is found as sgm.lr_outliers' fast path finds it: each right pixel x' marks the
// left pixels x' + dr(x') + (-1, 0, 1) with a disparity in [0, nd). dl, dr: (h, w) int32 in
// [0, nd); out: (h, w) uint8. Returns 0.
extern "C" int sand_sgm_lr_outliers(const int32_t* dl, const int32_t* dr, int64_t h, int64_t w, int64_t nd,
                                    uint8_t* out, int64_t threads) {
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    std::vector<uint8_t> any(static_cast<size_t>(w));
    for (int64_t y = y0; y < y1; ++y) {
      const int32_t* l = dl + y * w;
      const int32_t* r = dr + y * w;
      std::fill(any.begin(), any.end(), 0);
      for (int64_t xr = 0; xr < w; ++xr) {
        for (int delta = -1; delta <= 1; ++delta) {
          const int64_t d = static_cast<int64_t>(r[xr]) + delta, target = xr + d;
          if (d >= 0 && d < nd && target < w) any[target] = 1;
        }
      }
      uint8_t* o = out + y * w;
      for (int64_t x = 0; x < w; ++x) {
        const int64_t src = x - l[x];
        if (src < 0) {
          o[x] = 1;
        } else if (std::abs(static_cast<int64_t>(l[x]) - r[src]) <= 1) {
          o[x] = 0;
        } else {
          o[x] = any[x] ? 2 : 1;
        }
      }
    }
  });
  return 0;
}

// MC-CNN's interpolation (sgm.interpolate_outliers): occlusions (1) take the nearest match (0)
// to their left in the row, else the nearest to their right, else keep their own; then each
// mismatch (2) walks from itself in the 16 directions (dx, dy given as 32 doubles) with CUDA's
// rounding (half away from zero) to the first pixel inside the image that is not a mismatch,
// and takes the upper median of the (occlusion-filled) disparities found, or keeps its own.
// d: (h, w) float32; labels: (h, w) uint8; out: (h, w) float32. Returns 0.
extern "C" int sand_sgm_interpolate(const float* d, const uint8_t* labels, int64_t h, int64_t w,
                                    const double* dirs, float* out, int64_t threads) {
  std::vector<float> filled(d, d + h * w);
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    for (int64_t y = y0; y < y1; ++y) {
      const uint8_t* o = labels + y * w;
      float* f = filled.data() + y * w;
      int64_t last = -1, next = -1;  // the last match at or left of x; the first match right of it
      for (int64_t x = 0; x < w; ++x) {
        if (o[x] == 0) last = x;
        if (o[x] != 1) continue;
        if (last >= 0) {
          f[x] = d[y * w + last];
          continue;
        }
        if (next < x) {
          next = x + 1;
          while (next < w && o[next] != 0) ++next;
        }
        if (next < w) f[x] = d[y * w + next];
      }
    }
  });
  auto cuda_round = [](double v) -> int64_t {
    return static_cast<int64_t>(v >= 0 ? std::floor(v + 0.5) : std::ceil(v - 0.5));
  };
  std::memcpy(out, filled.data(), sizeof(float) * h * w);
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    float vals[16];
    for (int64_t y = y0; y < y1; ++y) {
      for (int64_t x = 0; x < w; ++x) {
        if (labels[y * w + x] != 2) continue;
        int count = 0;
        for (int j = 0; j < 16; ++j) {
          const double ddx = dirs[2 * j], ddy = dirs[2 * j + 1];
          double xx = static_cast<double>(x), yy = static_cast<double>(y);
          while (true) {
            const int64_t xi = cuda_round(xx), yi = cuda_round(yy);
            if (xi < 0 || xi >= w || yi < 0 || yi >= h) break;
            if (labels[yi * w + xi] != 2) {
              vals[count++] = filled[yi * w + xi];
              break;
            }
            xx += ddx;
            yy += ddy;
          }
        }
        if (count) {
          std::sort(vals, vals + count);
          out[y * w + x] = vals[count / 2];
        }
      }
    }
  });
  return 0;
}

// MC-CNN's subpixel enhancement (sgm.subpixel) in float64, as the NumPy function computes it:
// d - clip((C+ - C-) / (2 (C+ + C- - 2 C0)), -1, 1) where 1 <= d < nd - 1, the three costs are
// finite and the denominator exceeds 1e-5; d elsewhere. di: (h w) int32 in [0, nd); cost:
// (h w, nd) float32; out: (h w) float32. Returns 0.
extern "C" int sand_sgm_subpixel(const int32_t* di, const float* cost, int64_t pixels, int64_t nd, float* out,
                                 int64_t threads) {
  ParallelRows(pixels, threads, [&](int64_t p0, int64_t p1) {
    for (int64_t i = p0; i < p1; ++i) {
      const int64_t k = di[i];
      double v = static_cast<double>(k);
      if (k >= 1 && k < nd - 1) {
        const float* c = cost + i * nd;
        const double cn = c[k - 1], cz = c[k], cp = c[k + 1];
        const double denom = 2.0 * (cp + cn - 2.0 * cz);
        if (std::isfinite(cn) && std::isfinite(cp) && std::isfinite(cz) && denom > 1e-5) {
          v = static_cast<double>(k) - std::min(1.0, std::max(-1.0, (cp - cn) / denom));
        }
      }
      out[i] = static_cast<float>(v);
    }
  });
  return 0;
}

// The order statistics of rank r1 <= r2 of the k finite values v[0..k) within [lo, hi] (their
// minimum and maximum), exactly: the values are spread over 64 buckets of [lo, hi] by a
// monotone map (double arithmetic, so a larger value never falls in a lower bucket), the
// bucket holding each rank is found from the counts, and only its few values are partially
// sorted: about 5x less than std::nth_element over all of them. scratch: k floats.
static void TwoRanks(const float* v, int64_t k, int64_t r1, int64_t r2, float lo, float hi, float* scratch,
              float* out1, float* out2) {
  constexpr int kBuckets = 64;
  if (!(hi > lo)) {
    *out1 = *out2 = lo;
    return;
  }
  const double scale = kBuckets / (static_cast<double>(hi) - static_cast<double>(lo));
  int count[kBuckets + 1] = {};
  uint8_t bucket[256];
  const bool small = k <= 256;
  auto index = [&](float x) {
    const int b = static_cast<int>((static_cast<double>(x) - lo) * scale);
    return std::min(b, kBuckets - 1);
  };
  for (int64_t j = 0; j < k; ++j) {
    const int b = index(v[j]);
    if (small) bucket[j] = static_cast<uint8_t>(b);
    ++count[b + 1];
  }
  for (int b = 0; b < kBuckets; ++b) count[b + 1] += count[b];  // count[b]: values below bucket b
  auto rank = [&](int64_t r) {
    int b = 0;
    while (count[b + 1] <= r) ++b;
    int64_t m = 0;
    for (int64_t j = 0; j < k; ++j) {
      if ((small ? bucket[j] : index(v[j])) == b) scratch[m++] = v[j];
    }
    const int64_t i = r - count[b];
    std::nth_element(scratch, scratch + i, scratch + m);
    return scratch[i];
  };
  *out1 = rank(r1);
  *out2 = r2 == r1 ? *out1 : rank(r2);
}

// Per sampled pixel (every stride-th row and column) of a float32 (h, w, nd) cost,
// sgm.cost_contrast's gap: with the k >= 2 finite values sorted, (s[(k - 1) / 2] + s[k / 2]) / 2
// - s[0] in float64; NaN where k < 2 (left out by the caller). gaps: (ceil(h / stride),
// ceil(w / stride)) float64. Returns 0.
extern "C" int sand_sgm_contrast_gaps(const float* c, int64_t h, int64_t w, int64_t nd, int64_t stride,
                                      double* gaps, int64_t threads) {
  const int64_t hs = (h + stride - 1) / stride, ws = (w + stride - 1) / stride;
  ParallelRows(hs, threads, [&](int64_t r0, int64_t r1) {
    std::vector<float> v(static_cast<size_t>(nd)), scratch(static_cast<size_t>(nd));
    for (int64_t r = r0; r < r1; ++r) {
      for (int64_t s = 0; s < ws; ++s) {
        const float* p = c + ((r * stride) * w + s * stride) * nd;
        double* g = gaps + r * ws + s;
        int64_t k = 0;
        float lo = std::numeric_limits<float>::infinity(), hi = -lo;
        for (int64_t j = 0; j < nd; ++j) {
          const float x = p[j];
          if (std::isfinite(x)) {
            v[k++] = x;
            lo = std::min(lo, x);
            hi = std::max(hi, x);
          }
        }
        if (k < 2) {
          *g = std::numeric_limits<double>::quiet_NaN();
          continue;
        }
        float lower, upper;
        TwoRanks(v.data(), k, (k - 1) / 2, k / 2, lo, hi, scratch.data(), &lower, &upper);
        *g = (static_cast<double>(lower) + static_cast<double>(upper)) / 2 - static_cast<double>(lo);
      }
    }
  });
  return 0;
}

// The census transform of a standardised grey image as bit masks (sgm.census_features as
// bits): bit k of pixel p set where I(q_k) < I(p), q_k the k-th neighbour of the
// (2r + 1)^2 - 1 in row-major window order, the border replicated. r <= 3 (48 bits).
// gray: (h, w) float32; out: (h, w) uint64. Returns 0.
extern "C" int sand_sgm_census_bits(const float* gray, int64_t h, int64_t w, int64_t r, uint64_t* out,
                                    int64_t threads) {
  ParallelRows(h, threads, [&](int64_t y0, int64_t y1) {
    for (int64_t y = y0; y < y1; ++y) {
      for (int64_t x = 0; x < w; ++x) {
        const float centre = gray[y * w + x];
        uint64_t bits = 0;
        int k = 0;
        for (int64_t dy = -r; dy <= r; ++dy) {
          const int64_t yy = std::min(h - 1, std::max<int64_t>(0, y + dy));
          for (int64_t dx = -r; dx <= r; ++dx) {
            if (!dy && !dx) continue;
            const int64_t xx = std::min(w - 1, std::max<int64_t>(0, x + dx));
            bits |= static_cast<uint64_t>(gray[yy * w + xx] < centre) << k;
            ++k;
          }
        }
        out[y * w + x] = bits;
      }
    }
  });
  return 0;
}
