// XLA FFI custom calls into oneDNN's 2D convolution: forward, input gradient, weight gradient.
//
// Why: XLA:CPU (jaxlib 0.10) widens every bfloat16 convolution to float32, so a bfloat16
// SAND branch is no faster than a float32 one. oneDNN (the library PyTorch's CPU
// convolutions use) runs bfloat16 convolutions on AMX / AVX512-BF16 natively.
//
// Layouts are XLA's: activations NHWC, kernels HWIO, both dense row-major. oneDNN reads
// and writes the activations in place (its "nhwc" tag); only the kernel is reordered into
// the blocked layout the chosen implementation wants (kernels are small). Accumulation is
// float32 inside oneDNN; results are rounded once to the result buffer's type.
//
// Every handler takes the geometry as attributes (stride, dilation as XLA counts it, i.e.
// 1 = dense, and the four paddings) and derives the sizes from its buffers, which the
// Python side (sand_jax/onednn.py) has already checked.

#include <cstdint>
#include <cstdlib>
#include <new>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <utility>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using tag = dnnl::memory::format_tag;

namespace {

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

bool DnnlType(ffi::DataType t, memory::data_type* out) {
  switch (t) {
    case ffi::DataType::F32: *out = memory::data_type::f32; return true;
    case ffi::DataType::BF16: *out = memory::data_type::bf16; return true;
    default: return false;
  }
}

struct Geometry {
  int64_t sh, sw, dh, dw, pt, pb, pl, pr;
  memory::dims strides() const { return {sh, sw}; }
  memory::dims dilates() const { return {dh - 1, dw - 1}; }  // oneDNN: 0 = dense
  memory::dims pad_l() const { return {pt, pl}; }
  memory::dims pad_r() const { return {pb, pr}; }
};

// The three tensors of a convolution as oneDNN descriptors: activations in place (nhwc),
// the kernel as "any" (the implementation's own layout) plus the HWIO user layout.
struct Descs {
  memory::desc src, dst, wei_any, wei_user;
};

ffi::Error Rank4(const ffi::AnyBuffer& b, const char* what) {
  if (b.dimensions().size() != 4) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, std::string(what) + " must be rank 4");
  }
  return ffi::Error::Success();
}

// x: (N, H, W, Ci), w: (KH, KW, Ci, Co), y: (N, Ho, Wo, Co).
// The kernel is computed in ``compute`` (the activations' type) but may be held in another
// type (``wt``: a float32 master kernel): the reorder into the implementation's layout
// converts it, so XLA needs no separate cast.
Descs MakeDescs(ffi::Span<const int64_t> x, memory::data_type xt, ffi::Span<const int64_t> w,
                memory::data_type wt, ffi::Span<const int64_t> y, memory::data_type yt,
                memory::data_type compute) {
  Descs d;
  d.src = memory::desc({x[0], x[3], x[1], x[2]}, xt, tag::nhwc);
  d.dst = memory::desc({y[0], y[3], y[1], y[2]}, yt, tag::nhwc);
  memory::dims wd = {w[3], w[2], w[0], w[1]};  // (O, I, KH, KW), oneDNN's logical order
  d.wei_any = memory::desc(wd, compute, tag::any);
  d.wei_user = memory::desc(wd, wt, tag::hwio);
  return d;
}

// Per-thread, 64-byte aligned scratch memory that only grows: the reordered kernels and
// oneDNN's scratchpads are allocated once per XLA thread instead of once per call (per-call
// allocations of these sizes are mmap/munmap pairs and page faults, which cost more than a
// small convolution).
class Scratch {
 public:
  void* get(size_t bytes) {
    if (bytes > size_) {
      std::free(data_);
      size_ = (bytes + 63) / 64 * 64;
      data_ = std::aligned_alloc(64, size_);
      if (data_ == nullptr) throw std::bad_alloc();
    }
    return data_;
  }
  ~Scratch() { std::free(data_); }

 private:
  void* data_ = nullptr;
  size_t size_ = 0;
};

thread_local Scratch kernel_scratch, pad_scratch, src_scratch, dst_scratch;

// Activation descriptors for a primitive: XLA's nhwc buffers themselves, or (``blocked``)
// "any", i.e. the implementation's preferred (channel-blocked) layout, reached by a reorder
// per call. On AVX2, oneDNN 3.2's float32 weight gradient on nhwc takes 2.2x as long as on
// its nChw8c layout (what PyTorch feeds it), far more than the reorders cost; which of the
// three convolutions get blocked activations is the caller's choice (onednn.LAYOUTS).
memory::desc Activation(const memory::desc& user, bool blocked) {
  return blocked ? memory::desc(user.get_dims(), user.get_data_type(), tag::any) : user;
}

// ``user`` as the implementation reads it: the buffer itself, or its reorder into ``buf``.
memory ReadAs(const memory::desc& impl, const memory::desc& user, void* data, Scratch& buf,
              dnnl::stream& s) {
  memory mu(user, Engine(), data);
  if (impl == user) return mu;
  memory mi(impl, Engine(), buf.get(impl.get_size()));
  dnnl::reorder(mu, mi).execute(s, mu, mi);
  return mi;
}

// Where the implementation writes a result meant for ``user``: the buffer, or ``buf``
// (copied back by WriteBack after the primitive).
memory WriteTo(const memory::desc& impl, const memory::desc& user, void* data, Scratch& buf) {
  if (impl == user) return memory(user, Engine(), data);
  return memory(impl, Engine(), buf.get(impl.get_size()));
}

void WriteBack(memory written, const memory::desc& user, void* data, dnnl::stream& s) {
  if (written.get_desc() == user) return;
  memory mu(user, Engine(), data);
  dnnl::reorder(written, mu).execute(s, written, mu);
}

dnnl::stream& Stream() {
  thread_local dnnl::stream stream(Engine());
  return stream;
}

dnnl::primitive_attr UserScratchpad() {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return attr;
}

std::string Key(const char* kind, ffi::Span<const int64_t> a, ffi::Span<const int64_t> b,
                ffi::Span<const int64_t> c, int types, const Geometry& g, bool blocked) {
  std::string k(kind);
  k += blocked ? ":blocked" : ":nhwc";
  for (auto s : {a, b, c}) {
    for (int64_t v : s) k += "," + std::to_string(v);
    k += ";";
  }
  for (int64_t v : {int64_t(types), g.sh, g.sw, g.dh, g.dw, g.pt, g.pb, g.pl, g.pr}) {
    k += "," + std::to_string(v);
  }
  return k;
}

// Primitive descriptors are cached per geometry: creating one dispatches over every
// implementation, which would otherwise cost more than a small convolution itself. A
// primitive may be executed from several threads at once (XLA runs independent thunks
// concurrently); the kernel scratch buffers are allocated per call.
struct Cached {
  dnnl::primitive prim;
  memory::desc wei;      // the implementation's kernel layout (and type)
  bool reorder;          // whether it differs from the HWIO buffer's
  memory::desc scratch;  // the implementation's scratchpad
  // The implementation's layouts of the two activations (src or diff_src, dst or diff_dst):
  // XLA's nhwc itself unless the primitive was made with blocked activations.
  memory::desc src, dst;
};

std::mutex cache_mutex;

// One oneDNN execution at a time per process. Each already runs on every core (an OpenMP
// team of omp_get_max_threads()); XLA runs independent thunks concurrently (the pyramid's
// branches), and two teams at once oversubscribe the cores, where OpenMP's barriers make
// every thread wait for a descheduled one. Serialising loses no parallelism.
std::mutex execute_mutex;
std::unordered_map<std::string, std::shared_ptr<Cached>> cache;

template <typename Make>
std::shared_ptr<Cached> Lookup(const std::string& key, Make make) {
  {
    std::lock_guard<std::mutex> lock(cache_mutex);
    auto it = cache.find(key);
    if (it != cache.end()) return it->second;
  }
  auto made = std::make_shared<Cached>(make());
  std::lock_guard<std::mutex> lock(cache_mutex);
  return cache.emplace(key, made).first->second;
}

int TypeCode(memory::data_type a, memory::data_type b, memory::data_type c) {
  return int(a) * 10000 + int(b) * 100 + int(c);
}

template <typename F>
ffi::Error Guard(F f) {
  try {
    return f();
  } catch (const dnnl::error& e) {
    return ffi::Error(ffi::ErrorCode::kInternal, std::string("oneDNN: ") + e.what());
  } catch (const std::exception& e) {
    return ffi::Error(ffi::ErrorCode::kInternal, e.what());
  }
}

// The oneDNN types of a handler's three buffers (two operands, one result), else the error.
ffi::Error Types(const ffi::AnyBuffer& a, const ffi::AnyBuffer& b, const ffi::AnyBuffer& out,
                 memory::data_type* at, memory::data_type* bt, memory::data_type* outt) {
  if (!DnnlType(a.element_type(), at) || !DnnlType(b.element_type(), bt) ||
      !DnnlType(out.element_type(), outt)) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "dtypes must be float32 or bfloat16");
  }
  return ffi::Error::Success();
}

// Runs a cached primitive on ``args`` with its scratchpad in the per-thread buffer (the
// stream is in-order: a following reorder sees the result; wait() is the caller's, below).
void Enqueue(const Cached& c, dnnl::stream& s, std::unordered_map<int, memory> args) {
  args.emplace(DNNL_ARG_SCRATCHPAD, memory(c.scratch, Engine(), pad_scratch.get(c.scratch.get_size())));
  c.prim.execute(s, args);
}

// The kernel as the implementation reads it: the HWIO buffer itself, or its reorder (and
// conversion) into the per-thread kernel scratch.
memory Kernel(const Cached& c, const Descs& d, void* data, dnnl::stream& s) {
  memory wu(d.wei_user, Engine(), data);
  if (!c.reorder) return wu;
  memory wk(c.wei, Engine(), kernel_scratch.get(c.wei.get_size()));
  dnnl::reorder(wu, wk).execute(s, wu, wk);
  return wk;
}

// Runs ``f(stream)`` under the process-wide execution lock, then waits for the stream.
template <typename F>
ffi::Error Serially(F f) {
  std::lock_guard<std::mutex> serial(execute_mutex);
  dnnl::stream& s = Stream();
  f(s);
  s.wait();
  return ffi::Error::Success();
}

// The forward-training primitive descriptor a backward one is made from (oneDNN's hint).
dnnl::convolution_forward::primitive_desc ForwardHint(const memory::desc& src, const memory::desc& wei,
                                                      const memory::desc& dst, const Geometry& g) {
  return dnnl::convolution_forward::primitive_desc(
      Engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct, src, wei, dst,
      g.strides(), g.dilates(), g.pad_l(), g.pad_r());
}

ffi::Error ConvForward(ffi::AnyBuffer x, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> y,
                       int64_t sh, int64_t sw, int64_t dh, int64_t dw, int64_t pt, int64_t pb,
                       int64_t pl, int64_t pr, int64_t blocked) {
  return Guard([&]() -> ffi::Error {
    for (auto [b, n] : {std::pair{&x, "x"}, std::pair{&w, "w"}}) {
      if (auto e = Rank4(*b, n); e.failure()) return e;
    }
    memory::data_type xt, wt, yt;
    if (auto e = Types(x, w, *y, &xt, &wt, &yt); e.failure()) return e;
    Geometry g{sh, sw, dh, dw, pt, pb, pl, pr};
    Descs d = MakeDescs(x.dimensions(), xt, w.dimensions(), wt, y->dimensions(), yt, xt);
    auto key = Key("fwd", x.dimensions(), w.dimensions(), y->dimensions(), TypeCode(xt, wt, yt), g, blocked);
    auto c = Lookup(key, [&] {
      dnnl::convolution_forward::primitive_desc pd(
          Engine(), dnnl::prop_kind::forward_inference, dnnl::algorithm::convolution_direct,
          Activation(d.src, blocked), d.wei_any, Activation(d.dst, blocked), g.strides(), g.dilates(),
          g.pad_l(), g.pad_r(), UserScratchpad());
      return Cached{dnnl::convolution_forward(pd), pd.weights_desc(), pd.weights_desc() != d.wei_user,
                    pd.scratchpad_desc(), pd.src_desc(), pd.dst_desc()};
    });
    return Serially([&](dnnl::stream& s) {
      memory src = ReadAs(c->src, d.src, x.untyped_data(), src_scratch, s);
      memory dst = WriteTo(c->dst, d.dst, y->untyped_data(), dst_scratch);
      memory wk = Kernel(*c, d, w.untyped_data(), s);
      Enqueue(*c, s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wk}, {DNNL_ARG_DST, dst}});
      WriteBack(dst, d.dst, y->untyped_data(), s);
    });
  });
}

// dx (N, H, W, Ci) of the forward above, from dy (N, Ho, Wo, Co) and w.
ffi::Error ConvBackwardData(ffi::AnyBuffer dy, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> dx,
                            int64_t sh, int64_t sw, int64_t dh, int64_t dw, int64_t pt,
                            int64_t pb, int64_t pl, int64_t pr, int64_t blocked) {
  return Guard([&]() -> ffi::Error {
    memory::data_type gt, wt, xt;
    if (auto e = Types(dy, w, *dx, &gt, &wt, &xt); e.failure()) return e;
    Geometry g{sh, sw, dh, dw, pt, pb, pl, pr};
    Descs d = MakeDescs(dx->dimensions(), xt, w.dimensions(), wt, dy.dimensions(), gt, gt);
    auto key = Key("bwd_data", dx->dimensions(), w.dimensions(), dy.dimensions(), TypeCode(xt, wt, gt), g,
                   blocked);
    auto c = Lookup(key, [&] {
      memory::desc src = Activation(d.src, blocked), dst = Activation(d.dst, blocked);
      dnnl::convolution_backward_data::primitive_desc pd(
          Engine(), dnnl::algorithm::convolution_direct, src, d.wei_any, dst, g.strides(),
          g.dilates(), g.pad_l(), g.pad_r(), ForwardHint(src, d.wei_any, dst, g), UserScratchpad());
      return Cached{dnnl::convolution_backward_data(pd), pd.weights_desc(), pd.weights_desc() != d.wei_user,
                    pd.scratchpad_desc(), pd.diff_src_desc(), pd.diff_dst_desc()};
    });
    return Serially([&](dnnl::stream& s) {
      memory diff_dst = ReadAs(c->dst, d.dst, dy.untyped_data(), dst_scratch, s);
      memory diff_src = WriteTo(c->src, d.src, dx->untyped_data(), src_scratch);
      memory wk = Kernel(*c, d, w.untyped_data(), s);
      Enqueue(*c, s, {{DNNL_ARG_DIFF_DST, diff_dst}, {DNNL_ARG_WEIGHTS, wk}, {DNNL_ARG_DIFF_SRC, diff_src}});
      WriteBack(diff_src, d.src, dx->untyped_data(), s);
    });
  });
}

// dw (KH, KW, Ci, Co) of the forward above, from x (N, H, W, Ci) and dy (N, Ho, Wo, Co),
// summed over the batch and every pixel in float32 inside oneDNN.
ffi::Error ConvBackwardWeights(ffi::AnyBuffer x, ffi::AnyBuffer dy, ffi::Result<ffi::AnyBuffer> dw_out,
                               int64_t sh, int64_t sw, int64_t dh, int64_t dw, int64_t pt,
                               int64_t pb, int64_t pl, int64_t pr, int64_t blocked) {
  return Guard([&]() -> ffi::Error {
    memory::data_type xt, gt, wt;
    if (auto e = Types(x, dy, *dw_out, &xt, &gt, &wt); e.failure()) return e;
    Geometry g{sh, sw, dh, dw, pt, pb, pl, pr};
    Descs d = MakeDescs(x.dimensions(), xt, dw_out->dimensions(), wt, dy.dimensions(), gt, wt);
    auto key = Key("bwd_weights", x.dimensions(), dw_out->dimensions(), dy.dimensions(), TypeCode(xt, wt, gt), g,
                   blocked);
    auto c = Lookup(key, [&] {
      memory::desc src = Activation(d.src, blocked), dst = Activation(d.dst, blocked);
      // The forward hint is in the operands' type (its kernel type is the activations').
      memory::desc wei_hint(d.wei_any.get_dims(), xt, tag::any);
      dnnl::convolution_backward_weights::primitive_desc pd(
          Engine(), dnnl::algorithm::convolution_direct, src, d.wei_any, dst, g.strides(),
          g.dilates(), g.pad_l(), g.pad_r(), ForwardHint(src, wei_hint, dst, g), UserScratchpad());
      return Cached{dnnl::convolution_backward_weights(pd), pd.diff_weights_desc(),
                    pd.diff_weights_desc() != d.wei_user, pd.scratchpad_desc(), pd.src_desc(),
                    pd.diff_dst_desc()};
    });
    return Serially([&](dnnl::stream& s) {
      memory src = ReadAs(c->src, d.src, x.untyped_data(), src_scratch, s);
      memory diff_dst = ReadAs(c->dst, d.dst, dy.untyped_data(), dst_scratch, s);
      memory wu(d.wei_user, Engine(), dw_out->untyped_data());
      memory wk = c->reorder ? memory(c->wei, Engine(), kernel_scratch.get(c->wei.get_size())) : wu;
      Enqueue(*c, s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, diff_dst}, {DNNL_ARG_DIFF_WEIGHTS, wk}});
      if (c->reorder) dnnl::reorder(wk, wu).execute(s, wk, wu);
    });
  });
}

}  // namespace

#define SAND_CONV_ATTRS                                                                       \
  .Attr<int64_t>("stride_h").Attr<int64_t>("stride_w").Attr<int64_t>("dilation_h")            \
      .Attr<int64_t>("dilation_w").Attr<int64_t>("pad_top").Attr<int64_t>("pad_bottom")       \
      .Attr<int64_t>("pad_left").Attr<int64_t>("pad_right").Attr<int64_t>("blocked")

XLA_FFI_DEFINE_HANDLER_SYMBOL(SandConvForward, ConvForward,
                              ffi::Ffi::Bind().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>() SAND_CONV_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(SandConvBackwardData, ConvBackwardData,
                              ffi::Ffi::Bind().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>() SAND_CONV_ATTRS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(SandConvBackwardWeights, ConvBackwardWeights,
                              ffi::Ffi::Bind().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>() SAND_CONV_ATTRS);

// The instruction set oneDNN dispatches to on this CPU (dnnl_cpu_isa_t) and its version,
// for the benchmarks' and describe's reports.
extern "C" int sand_onednn_effective_isa() { return int(dnnl::get_effective_cpu_isa()); }
extern "C" int sand_onednn_version() {
  const dnnl_version_t* v = dnnl_version();
  return v->major * 10000 + v->minor * 100 + v->patch;
}
