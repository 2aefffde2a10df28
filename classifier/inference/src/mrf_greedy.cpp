#include "semmap/classifier/mrf_greedy.h"

#include <algorithm>
#include <cmath>
#include <deque>

#include <Eigen/Eigenvalues>

#include "bytes.h"
#include "parallel.h"
#include "semmap/classifier/unary_backend.h"

namespace semmap::classifier {

using internal::kMinParallel;
using internal::kThreads;
namespace {

// Neighbourhood shape of node v over {v} and its graph neighbours, each value in [0, 1]:
// linearity, planarity, scattering of the position covariance, then (with normals) the
// vertical component of the mean normal and the normals' spread 1 - |mean|.
Matrix ShapeFeatures(const Scene& s, bool normals) {
  const Graph& g = s.graph;
  const int n = g.num_nodes;
  Matrix out(n, normals ? 5 : 3);
  ParallelFor(n, kThreads, kMinParallel, [&](long long b, long long e, int) {
    for (long long v = b; v < e; ++v) {
      Eigen::Vector3d mean = s.geometry.positions.row(v).cast<double>().transpose();
      Eigen::Vector3d nm = Eigen::Vector3d::Zero();
      if (normals) nm = s.geometry.normals.row(v).cast<double>().transpose();
      for (int k = g.offsets[v]; k < g.offsets[v + 1]; ++k) {
        mean += s.geometry.positions.row(g.adjacent[k]).cast<double>().transpose();
        if (normals) {
          Eigen::Vector3d nj = s.geometry.normals.row(g.adjacent[k]).cast<double>().transpose();
          if (nj.dot(nm) < 0) nj = -nj;  // normals are unoriented
          nm += nj;
        }
      }
      const double cnt = 1 + g.degree(static_cast<int>(v));
      mean /= cnt;
      Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
      auto add = [&](int j) {
        const Eigen::Vector3d d = s.geometry.positions.row(j).cast<double>().transpose() - mean;
        cov += d * d.transpose();
      };
      add(static_cast<int>(v));
      for (int k = g.offsets[v]; k < g.offsets[v + 1]; ++k) add(g.adjacent[k]);
      Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(cov / cnt, Eigen::EigenvaluesOnly);
      const Eigen::Vector3d ev = es.eigenvalues().cwiseMax(0.0);  // ascending
      const double l1 = ev[2], l2 = ev[1], l3 = ev[0];
      if (l1 > 1e-12) {
        out(v, 0) = static_cast<float>((l1 - l2) / l1);
        out(v, 1) = static_cast<float>((l2 - l3) / l1);
        out(v, 2) = static_cast<float>(l3 / l1);
      } else {
        out.row(v).head(3).setZero();
      }
      if (normals) {
        nm /= cnt;
        const double len = nm.norm();
        out(v, 3) = static_cast<float>(len > 1e-12 ? std::abs(nm.z()) / len : 0.0);
        out(v, 4) = static_cast<float>(std::clamp(1.0 - len, 0.0, 1.0));
      }
    }
  });
  return out;
}

class MrfGreedy : public MrfGreedyBackend {
 public:
  explicit MrfGreedy(const MrfGreedyParams& p) : p_(p), forest_(MakeRandomForest(p.forest)) {}
  std::string name() const override { return "mrf.greedy"; }
  BackendCapabilities capabilities() const override {
    BackendCapabilities c;
    c.needs_graph = true;
    // Before training the shape features are wanted whenever use_shape is on (the scenes must
    // carry positions and normals for them); afterwards the trained model says.
    c.needs_positions = c_ == 0 ? p_.use_shape : shape_ > 0;
    c.needs_normals = c_ == 0 ? p_.use_shape : shape_ > 3;
    return c;
  }
  int num_classes() const override { return c_; }

  Status Train(const std::vector<Scene>& scenes, int num_classes) override {
    if (scenes.empty()) return Status::InvalidArgument("mrf.greedy: no training scenes");
    if (p_.bins < 2 || p_.bins > 256)
      return Status::InvalidArgument("mrf.greedy: bins must be in [2, 256]");
    const int d = static_cast<int>(scenes[0].features.cols());
    BackendCapabilities caps;
    caps.needs_graph = true;
    for (size_t s = 0; s < scenes.size(); ++s)
      SEMMAP_RETURN_IF_ERROR(ValidateScene(scenes[s], caps, d, 0, num_classes, true)
                                 .WithContext("mrf.greedy: training scene " + std::to_string(s)));
    bool positions = p_.use_shape, normals = p_.use_shape;
    for (const auto& s : scenes) {
      positions = positions && s.geometry.positions.rows() == s.features.rows();
      normals = normals && s.geometry.normals.rows() == s.features.rows();
    }
    Matrix x;
    std::vector<int> y;
    StackScenes(scenes, &x, &y);
    SEMMAP_RETURN_IF_ERROR(forest_->Train(x, y, num_classes));
    c_ = num_classes;
    b_ = p_.bins;
    shape_ = positions ? (normals ? 5 : 3) : 0;
    max_degree_ = 1;
    for (const auto& s : scenes)
      for (int v = 0; v < s.graph.num_nodes; ++v)
        max_degree_ = std::max(max_degree_, s.graph.degree(v));
    // Histogram counts.
    std::vector<double> frac(static_cast<size_t>(c_) * c_ * b_, 0.0),
        deg(static_cast<size_t>(c_) * b_, 0.0), shp(static_cast<size_t>(shape_) * c_ * b_, 0.0);
    std::vector<double> frac_total(c_, 0.0), total(c_, 0.0);
    std::vector<int> cnt(c_);
    for (const auto& s : scenes) {
      const Matrix sf = shape_ > 0 ? ShapeFeatures(s, shape_ > 3) : Matrix();
      for (int v = 0; v < s.graph.num_nodes; ++v) {
        const int l = s.labels[v];
        if (l < 0) continue;
        std::fill(cnt.begin(), cnt.end(), 0);
        int labelled = 0;
        for (int k = s.graph.offsets[v]; k < s.graph.offsets[v + 1]; ++k) {
          const int lj = s.labels[s.graph.adjacent[k]];
          if (lj >= 0) {
            ++cnt[lj];
            ++labelled;
          }
        }
        if (labelled > 0) {
          for (int c = 0; c < c_; ++c)
            frac[(static_cast<size_t>(c) * c_ + l) * b_ +
                 Bin(static_cast<double>(cnt[c]) / labelled)] += 1;
          frac_total[l] += 1;
        }
        deg[static_cast<size_t>(l) * b_ + DegreeBin(s.graph.degree(v))] += 1;
        for (int q = 0; q < shape_; ++q)
          shp[(static_cast<size_t>(q) * c_ + l) * b_ + Bin(sf(v, q))] += 1;
        total[l] += 1;
      }
    }
    // MAP estimate with a symmetric Dirichlet prior: (count + alpha) / (n + alpha b).
    const double alpha = 100.0 / b_;
    auto to_log = [&](const std::vector<double>& counts, const std::vector<double>& n_per_label,
                      int features) {
      std::vector<float> out(counts.size());
      for (int f = 0; f < features; ++f)
        for (int l = 0; l < c_; ++l)
          for (int k = 0; k < b_; ++k) {
            const size_t i = (static_cast<size_t>(f) * c_ + l) * b_ + k;
            out[i] =
                static_cast<float>(std::log((counts[i] + alpha) / (n_per_label[l] + alpha * b_)));
          }
      return out;
    };
    frac_lp_ = to_log(frac, frac_total, c_);
    deg_lp_ = to_log(deg, total, 1);
    shape_lp_ = to_log(shp, total, shape_);
    if (!(p_.neighbourhood_weight >= 0.0f))
      return Status::InvalidArgument("mrf.greedy: neighbourhood_weight must be >= 0");
    Rescale();
    return Status::Ok();
  }

  StatusOr<Inference> Infer(const Scene& scene) const override {
    return InferWithTrace(scene, nullptr);
  }

  StatusOr<double> LogLikelihood(const Scene& scene,
                                 const std::vector<int>& labels) const override {
    SEMMAP_ASSIGN_OR_RETURN(Prepared pr, Prepare(scene));
    if (labels.size() != static_cast<size_t>(scene.graph.num_nodes))
      return Status::InvalidArgument("mrf.greedy: labels must have one entry per node");
    for (int l : labels)
      if (l < 0 || l >= c_) return Status::InvalidArgument("mrf.greedy: labels outside [0, C)");
    return Total(scene.graph, pr, labels);
  }

  StatusOr<Inference> InferWithTrace(const Scene& scene,
                                     std::vector<double>* trace) const override {
    SEMMAP_ASSIGN_OR_RETURN(Prepared pr, Prepare(scene));
    const Graph& g = scene.graph;
    const int n = g.num_nodes;
    std::vector<int> l(n);
    for (int v = 0; v < n; ++v) {
      int best = 0;
      for (int c = 1; c < c_; ++c)
        if (pr.vertex(v, c) > pr.vertex(v, best)) best = c;
      l[v] = best;
    }
    // Neighbour label counts, kept up to date as labels move.
    std::vector<int> cnt(static_cast<size_t>(n) * c_, 0);
    for (int v = 0; v < n; ++v)
      for (int k = g.offsets[v]; k < g.offsets[v + 1]; ++k)
        ++cnt[static_cast<size_t>(v) * c_ + l[g.adjacent[k]]];
    double ll = 0;
    if (trace) {
      trace->clear();
      ll = Total(g, pr, l);
      trace->push_back(ll);
    }
    std::deque<int> queue;
    std::vector<char> queued(n, 1);
    for (int v = 0; v < n; ++v) queue.push_back(v);
    std::vector<double> delta(c_);
    const long long max_pops =
        static_cast<long long>(std::max(1, p_.max_pops_per_node)) * std::max(1, n);
    long long pops = 0;
    while (!queue.empty() && pops < max_pops) {
      const int v = queue.front();
      queue.pop_front();
      queued[v] = 0;
      ++pops;
      Deltas(g, pr, l, cnt, v, &delta);
      int best = l[v];
      for (int c = 0; c < c_; ++c)
        if (delta[c] > delta[best] + 1e-9) best = c;
      if (best == l[v]) continue;
      const int old = l[v];
      for (int k = g.offsets[v]; k < g.offsets[v + 1]; ++k) {
        const int j = g.adjacent[k];
        --cnt[static_cast<size_t>(j) * c_ + old];
        ++cnt[static_cast<size_t>(j) * c_ + best];
        if (!queued[j]) {
          queued[j] = 1;
          queue.push_back(j);
        }
      }
      l[v] = best;
      if (trace && static_cast<int>(trace->size()) < p_.max_trace) {
        ll += delta[best];
        trace->push_back(ll);
      }
    }
    // Distribution: the local conditional of each node given its neighbours' final labels.
    Inference out;
    out.probabilities.resize(n, c_);
    for (int v = 0; v < n; ++v) {
      Deltas(g, pr, l, cnt, v, &delta);
      const double mx = *std::max_element(delta.begin(), delta.end());
      double sum = 0;
      for (int c = 0; c < c_; ++c) sum += std::exp(delta[c] - mx);
      for (int c = 0; c < c_; ++c)
        out.probabilities(v, c) = static_cast<float>(std::exp(delta[c] - mx) / sum);
    }
    out.labels = std::move(l);
    return out;
  }

  StatusOr<std::string> Save() const override {
    if (c_ == 0) return Status::FailedPrecondition("mrf.greedy: not trained");
    SEMMAP_ASSIGN_OR_RETURN(std::string forest, forest_->Save());
    internal::ModelWriter w("SMGM", 1);
    w.Str(forest);
    w.I32(c_);
    w.I32(b_);
    w.I32(max_degree_);
    w.I32(shape_);
    w.Floats(frac_lp_);
    w.Floats(deg_lp_);
    w.Floats(shape_lp_);
    return std::move(w).Take();
  }

  Status Load(const std::string& bytes) override {
    internal::ModelReader r(bytes, "mrf.greedy");
    uint32_t version;
    SEMMAP_RETURN_IF_ERROR(r.Header("SMGM", 1, &version));
    std::string forest;
    int32_t c = 0, b = 0, md = 0, sh = 0;
    std::vector<float> fl, dl, sl;
    SEMMAP_RETURN_IF_ERROR(r.Str(&forest));
    SEMMAP_RETURN_IF_ERROR(r.I32(&c));
    SEMMAP_RETURN_IF_ERROR(r.I32(&b));
    SEMMAP_RETURN_IF_ERROR(r.I32(&md));
    SEMMAP_RETURN_IF_ERROR(r.I32(&sh));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&fl));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&dl));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&sl));
    SEMMAP_RETURN_IF_ERROR(r.Done());
    if (c < 2 || b < 2 || md < 1 || (sh != 0 && sh != 3 && sh != 5) ||
        fl.size() != static_cast<size_t>(c) * c * b || dl.size() != static_cast<size_t>(c) * b ||
        sl.size() != static_cast<size_t>(sh) * c * b)
      return Status::DataLoss("mrf.greedy: inconsistent sizes in the model bytes");
    auto f = MakeRandomForest(p_.forest);
    SEMMAP_RETURN_IF_ERROR(f->Load(forest));
    if (f->num_classes() != c) return Status::DataLoss("mrf.greedy: forest class count differs");
    forest_ = std::move(f);
    c_ = c;
    b_ = b;
    max_degree_ = md;
    shape_ = sh;
    frac_lp_ = std::move(fl);
    deg_lp_ = std::move(dl);
    shape_lp_ = std::move(sl);
    Rescale();
    return Status::Ok();
  }

 private:
  struct Prepared {
    Matrix vertex;  // log phi_V, N x C
    Matrix node;    // label-count-independent neighbourhood terms per (node, label): degree, shape
  };

  // The tables used by inference: the learned log-probabilities times the neighbourhood weight
  // (a parameter, not a learned value, so the stored tables stay unscaled).
  void Rescale() {
    const float w = p_.neighbourhood_weight;
    frac_w_ = frac_lp_;
    deg_w_ = deg_lp_;
    shape_w_ = shape_lp_;
    for (auto* table : {&frac_w_, &deg_w_, &shape_w_})
      for (float& v : *table) v *= w;
  }

  int Bin(double x) const { return std::clamp(static_cast<int>(x * b_), 0, b_ - 1); }
  int DegreeBin(int d) const {
    return std::clamp(static_cast<int>(static_cast<double>(d) * b_ / (max_degree_ + 1)), 0, b_ - 1);
  }
  float FracLp(int c, int l, int count, int degree) const {
    return frac_w_[(static_cast<size_t>(c) * c_ + l) * b_ +
                   Bin(static_cast<double>(count) / degree)];
  }

  StatusOr<Prepared> Prepare(const Scene& scene) const {
    if (c_ == 0) return Status::FailedPrecondition("mrf.greedy: not trained");
    SEMMAP_RETURN_IF_ERROR(
        ValidateScene(scene, capabilities(), forest_->num_features(), 0, c_, false));
    Prepared pr;
    SEMMAP_ASSIGN_OR_RETURN(Matrix p, forest_->Predict(scene.features));
    pr.vertex = p.array().log().matrix();  // the forest floors its probabilities
    const int n = scene.graph.num_nodes;
    pr.node.resize(n, c_);
    const Matrix sf = shape_ > 0 ? ShapeFeatures(scene, shape_ > 3) : Matrix();
    for (int v = 0; v < n; ++v)
      for (int l = 0; l < c_; ++l) {
        float t = deg_w_[static_cast<size_t>(l) * b_ + DegreeBin(scene.graph.degree(v))];
        for (int q = 0; q < shape_; ++q)
          t += shape_w_[(static_cast<size_t>(q) * c_ + l) * b_ + Bin(sf(v, q))];
        pr.node(v, l) = t;
      }
    return pr;
  }

  // log phi_V(l_v) + log phi_N(l_v, l_N(v)) for one node given its neighbour label counts.
  double NodeTerm(const Prepared& pr, int v, int l, const int* cnt, int degree) const {
    double t = pr.vertex(v, l) + pr.node(v, l);
    if (degree > 0)
      for (int c = 0; c < c_; ++c) t += FracLp(c, l, cnt[c], degree);
    return t;
  }

  double Total(const Graph& g, const Prepared& pr, const std::vector<int>& l) const {
    std::vector<int> cnt(c_);
    double total = 0;
    for (int v = 0; v < g.num_nodes; ++v) {
      std::fill(cnt.begin(), cnt.end(), 0);
      for (int k = g.offsets[v]; k < g.offsets[v + 1]; ++k) ++cnt[l[g.adjacent[k]]];
      total += NodeTerm(pr, v, l[v], cnt.data(), g.degree(v));
    }
    return total;
  }

  // delta[x] = likelihood change when v's label becomes x (eq. 2 less the terms that do not
  // involve l_v); delta[l_v] = 0.
  void Deltas(const Graph& g, const Prepared& pr, const std::vector<int>& l,
              const std::vector<int>& cnt, int v, std::vector<double>* delta) const {
    const int old = l[v];
    const int* cv = &cnt[static_cast<size_t>(v) * c_];
    const int dv = g.degree(v);
    const double base = NodeTerm(pr, v, old, cv, dv);
    for (int x = 0; x < c_; ++x) {
      if (x == old) {
        (*delta)[x] = 0;
        continue;
      }
      double d = NodeTerm(pr, v, x, cv, dv) - base;
      for (int k = g.offsets[v]; k < g.offsets[v + 1]; ++k) {
        const int j = g.adjacent[k];
        const int lj = l[j], dj = g.degree(j);
        const int* cj = &cnt[static_cast<size_t>(j) * c_];
        d += FracLp(old, lj, cj[old] - 1, dj) - FracLp(old, lj, cj[old], dj);
        d += FracLp(x, lj, cj[x] + 1, dj) - FracLp(x, lj, cj[x], dj);
      }
      (*delta)[x] = d;
    }
  }

  MrfGreedyParams p_;
  std::unique_ptr<UnaryModel> forest_;
  int c_ = 0, b_ = 10, max_degree_ = 1, shape_ = 0;
  std::vector<float> frac_lp_, deg_lp_, shape_lp_;
  std::vector<float> frac_w_, deg_w_, shape_w_;  // scaled by neighbourhood_weight
};

}  // namespace

std::unique_ptr<MrfGreedyBackend> MakeMrfGreedy(const MrfGreedyParams& params) {
  return std::make_unique<MrfGreedy>(params);
}

const ParamSet<MrfGreedyOptions>& MrfGreedyParamSet() {
  static const ParamSet<MrfGreedyOptions>* params = [] {
    using O = MrfGreedyOptions;
    auto* p = new ParamSet<O>();
    p->Add("mrf_bins", &O::mrf_bins, "Histogram bins per neighbourhood feature",
           ParamRange::Between(2, 256))
        .Add("mrf_neighbourhood_weight", &O::mrf_neighbourhood_weight,
             "Exponent of the neighbourhood potentials (1: the paper's product)",
             ParamRange::Between(0, 10));
    DeclareForestParams(p);
    return p;
  }();
  return *params;
}

MrfGreedyParams ToMrfGreedyParams(const MrfGreedyOptions& o) {
  MrfGreedyParams p;
  p.forest = ToRandomForestParams(o);
  p.bins = o.mrf_bins;
  p.neighbourhood_weight = static_cast<float>(o.mrf_neighbourhood_weight);
  return p;
}

}  // namespace semmap::classifier
