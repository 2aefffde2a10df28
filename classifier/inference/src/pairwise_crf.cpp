#include "semmap/classifier/pairwise_crf.h"

#include <algorithm>
#include <cmath>

#include <LBFGS.h>

#include "bytes.h"
#include "crf_model.h"
#include "parallel.h"
#include "semmap/classifier/unary_backend.h"

namespace semmap::classifier {

using internal::kMinParallel;
using internal::kThreads;
namespace internal {

Matrix NodeDesign(const CrfModel& m, const Matrix& x) {
  Matrix out(x.rows(), m.d + 1);
  for (Eigen::Index i = 0; i < x.rows(); ++i) {
    for (int k = 0; k < m.d; ++k) out(i, k) = (x(i, k) - m.node_mean[k]) * m.node_scale[k];
    out(i, m.d) = 1;
  }
  return out;
}

Matrix EdgeDesign(const CrfModel& m, const Matrix& ef, int num_edges) {
  Matrix out(num_edges, m.f + 1);
  for (int e = 0; e < num_edges; ++e) {
    for (int k = 0; k < m.f; ++k) out(e, k) = (ef(e, k) - m.edge_mean[k]) * m.edge_scale[k];
    out(e, m.f) = 1;
  }
  return out;
}

Matrix NodeLogPotentials(const CrfModel& m, const Matrix& design) {
  Matrix u(m.c, m.d + 1);
  for (int a = 0; a < m.c; ++a)
    for (int k = 0; k <= m.d; ++k) u(a, k) = static_cast<float>(m.w[a * (m.d + 1) + k]);
  return design * u.transpose();
}

LinearEdgeLogPotentials::LinearEdgeLogPotentials(const CrfModel* m, const Matrix* edge_design)
    : m_(m), design_(edge_design), pair_values_(m->num_pairs()) {
  v_.resize(m->num_pairs(), m->f + 1);
  for (int p = 0; p < m->num_pairs(); ++p)
    for (int k = 0; k <= m->f; ++k)
      v_(p, k) = static_cast<float>(m->w[m->v_offset() + p * (m->f + 1) + k]);
}

void LinearEdgeLogPotentials::Fill(int edge, float* out) const {
  const int c = m_->c;
  Eigen::Map<Eigen::VectorXf> pv(pair_values_.data(), m_->num_pairs());
  pv.noalias() = v_ * design_->row(edge).transpose();
  for (int a = 0; a < c; ++a)
    for (int b = 0; b < c; ++b) {
      const int p = m_->pair(a, b);
      out[a * c + b] = p < 0 ? 0.0f : pair_values_[p];
    }
}

void LinearEdgeLogPotentials::FillDiagonal(int edge, int num_labels, float* out) const {
  const int pairs = m_->num_pairs();
  if (diagonal_values_.empty()) {
    // Once per object: every edge's pair values, each computed as Fill computes it (so the
    // values are the same to the bit), instead of once per message.
    const Eigen::Index edges = design_->rows();
    diagonal_values_.resize(static_cast<size_t>(edges) * pairs);
    for (Eigen::Index e = 0; e < edges; ++e) {
      Eigen::Map<Eigen::VectorXf> pv(&diagonal_values_[static_cast<size_t>(e) * pairs], pairs);
      pv.noalias() = v_ * design_->row(e).transpose();
    }
  }
  const float* values = &diagonal_values_[static_cast<size_t>(edge) * pairs];
  if (pairs == 1) {
    std::fill_n(out, num_labels, values[0]);  // Potts: one value for every label
  } else {
    std::copy_n(values, num_labels, out);  // associative: pair(a, a) == a
  }
}

}  // namespace internal

namespace {

using internal::CrfModel;

struct Prepared {
  Matrix node_design, edge_design;
  const Scene* scene;
  std::vector<float> weight;  // per node: class weight of its label (0 when ignored)
};

void Standardize(const std::vector<const Matrix*>& mats, int cols, Eigen::VectorXf* mean,
                 Eigen::VectorXf* scale) {
  *mean = Eigen::VectorXf::Zero(cols);
  *scale = Eigen::VectorXf::Ones(cols);
  if (cols == 0) return;
  double n = 0;
  Eigen::VectorXd s = Eigen::VectorXd::Zero(cols), s2 = Eigen::VectorXd::Zero(cols);
  for (const Matrix* m : mats)
    for (Eigen::Index i = 0; i < m->rows(); ++i) {
      const Eigen::VectorXd r = m->row(i).transpose().cast<double>();
      s += r;
      s2 += r.cwiseAbs2();
      ++n;
    }
  if (n == 0) return;
  for (int k = 0; k < cols; ++k) {
    const double mu = s[k] / n;
    const double sd = std::sqrt(std::max(0.0, s2[k] / n - mu * mu));
    (*mean)[k] = static_cast<float>(mu);
    (*scale)[k] = sd > 1e-6 ? static_cast<float>(1.0 / sd) : 1.0f;
  }
}

class PairwiseCrf : public Backend {
 public:
  explicit PairwiseCrf(const PairwiseCrfParams& p) : p_(p) {}
  std::string name() const override { return "crf.lbp"; }
  BackendCapabilities capabilities() const override {
    BackendCapabilities c;
    c.needs_graph = true;
    c.needs_edge_features = true;
    return c;
  }
  int num_classes() const override { return m_.c; }

  Status Train(const std::vector<Scene>& scenes, int num_classes) override {
    if (scenes.empty()) return Status::InvalidArgument("crf.lbp: no training scenes");
    if (num_classes < 2) return Status::InvalidArgument("crf.lbp: num_classes must be >= 2");
    const int d = static_cast<int>(scenes[0].features.cols());
    const int f = static_cast<int>(scenes[0].edge_features.cols());
    for (size_t s = 0; s < scenes.size(); ++s)
      SEMMAP_RETURN_IF_ERROR(ValidateScene(scenes[s], capabilities(), d, f, num_classes, true)
                                 .WithContext("crf.lbp: training scene " + std::to_string(s)));
    if (d < 1) return Status::InvalidArgument("crf.lbp: scene.features needs >= 1 column");
    CrfModel m;
    m.c = num_classes;
    m.d = d;
    m.f = f;
    m.form = p_.form;
    std::vector<const Matrix*> nodes, edges;
    std::vector<int> all_labels;
    for (const auto& s : scenes) {
      nodes.push_back(&s.features);
      if (f > 0) edges.push_back(&s.edge_features);
      all_labels.insert(all_labels.end(), s.labels.begin(), s.labels.end());
    }
    // Forest unaries: the node "features" of the log-linear model are the log-probabilities of
    // a forest that did not see the centre nodes of the training objective.
    std::vector<Matrix> forest_x;
    std::vector<bool> centre(all_labels.size(), true);
    std::unique_ptr<UnaryModel> forest;
    if (p_.unary == CrfUnary::kForest) {
      Matrix x;
      std::vector<int> y;
      StackScenes(scenes, &x, &y);
      const int stride = std::max(1, p_.forest_stride);
      std::vector<int> forest_y = y;
      if (stride > 1) {
        int k = 0;
        for (size_t i = 0; i < y.size(); ++i)
          if (y[i] >= 0) {
            if (k++ % stride == 0)
              centre[i] = false;  // trains the forest, not a centre of the objective
            else
              forest_y[i] = -1;
          }
      }
      forest = MakeRandomForest(p_.forest);
      SEMMAP_RETURN_IF_ERROR(forest->Train(x, forest_y, num_classes).WithContext("crf.lbp"));
      for (const auto& s : scenes) {
        SEMMAP_ASSIGN_OR_RETURN(Matrix pr, forest->Predict(s.features));
        forest_x.push_back(pr.array().log().matrix());
      }
      if (stride > 1)
        SEMMAP_RETURN_IF_ERROR(forest->Train(x, y, num_classes).WithContext("crf.lbp"));
      nodes.clear();
      for (const auto& fx : forest_x) nodes.push_back(&fx);
      m.d = num_classes;
    }
    const int node_cols = m.d;
    Standardize(nodes, node_cols, &m.node_mean, &m.node_scale);
    const bool unit_unary = forest && p_.unit_unary;
    if (unit_unary) {
      // Node potential = log p_RF(y_i | x_i) itself: no standardization, U fixed to identity.
      m.node_mean.setZero();
      m.node_scale.setOnes();
    }
    Standardize(edges, f, &m.edge_mean, &m.edge_scale);
    m.w.assign(m.size(), 0.0);
    if (unit_unary)
      for (int a = 0; a < num_classes; ++a) m.w[static_cast<size_t>(a) * (m.d + 1) + a] = 1.0;
    std::vector<float> cw(num_classes, 1.0f);
    if (p_.class_weighted)
      cw = InverseFrequencyWeights(all_labels, num_classes, p_.class_weight_power);
    std::vector<Prepared> prep(scenes.size());
    size_t offset = 0;
    for (size_t s = 0; s < scenes.size(); ++s) {
      prep[s].scene = &scenes[s];
      prep[s].node_design = internal::NodeDesign(m, forest ? forest_x[s] : scenes[s].features);
      prep[s].edge_design = internal::EdgeDesign(m, scenes[s].edge_features,
                                                 static_cast<int>(scenes[s].graph.edges.size()));
      prep[s].weight.resize(scenes[s].labels.size());
      for (size_t i = 0; i < scenes[s].labels.size(); ++i)
        prep[s].weight[i] =
            scenes[s].labels[i] >= 0 && centre[offset + i] ? cw[scenes[s].labels[i]] : 0.0f;
      offset += scenes[s].labels.size();
    }
    Status st = p_.training == CrfTraining::kPseudoLikelihood ? TrainPseudoLikelihood(prep, &m)
                                                              : TrainSgd(prep, &m);
    if (!st.ok()) return st;
    m_ = std::move(m);
    raw_features_ = d;
    forest_ = std::move(forest);
    return Status::Ok();
  }

  StatusOr<Inference> Infer(const Scene& scene) const override {
    if (m_.c == 0) return Status::FailedPrecondition("crf.lbp: not trained");
    SEMMAP_RETURN_IF_ERROR(ValidateScene(scene, capabilities(), raw_features_, m_.f, m_.c, false));
    Matrix nd;
    if (forest_) {
      SEMMAP_ASSIGN_OR_RETURN(Matrix pr, forest_->Predict(scene.features));
      nd = internal::NodeDesign(m_, pr.array().log().matrix());
    } else {
      nd = internal::NodeDesign(m_, scene.features);
    }
    const Matrix ed =
        internal::EdgeDesign(m_, scene.edge_features, static_cast<int>(scene.graph.edges.size()));
    const Matrix unary = internal::NodeLogPotentials(m_, nd);
    // The inference scale of the edge potentials (a parameter, not a learned weight).
    CrfModel scaled = m_;
    for (size_t k = scaled.v_offset(); k < scaled.size(); ++k) scaled.w[k] *= p_.pairwise_scale;
    internal::LinearEdgeLogPotentials pair(&scaled, &ed);
    SEMMAP_ASSIGN_OR_RETURN(LbpResult r, RunLbp(unary, scene.graph, pair, p_.lbp));
    Inference out;
    out.probabilities = std::move(r.beliefs);
    out.labels = std::move(r.labels);
    return out;
  }

  StatusOr<std::string> Save() const override {
    if (m_.c == 0) return Status::FailedPrecondition("crf.lbp: not trained");
    internal::ModelWriter w("SMCL", 2);
    w.I32(m_.c);
    w.I32(m_.d);
    w.I32(m_.f);
    w.I32(static_cast<int>(m_.form));
    auto vec = [](const Eigen::VectorXf& v) {
      return std::vector<float>(v.data(), v.data() + v.size());
    };
    w.Floats(vec(m_.node_mean));
    w.Floats(vec(m_.node_scale));
    w.Floats(vec(m_.edge_mean));
    w.Floats(vec(m_.edge_scale));
    std::vector<float> wf(m_.w.begin(), m_.w.end());
    w.Floats(wf);
    w.I32(static_cast<int>(p_.lbp.mode));
    w.F32(p_.lbp.damping);
    w.F32(p_.lbp.tolerance);
    w.I32(p_.lbp.max_iterations);
    // Version 2: the unary kind, the raw feature count and the forest (empty for kFeatures).
    w.I32(forest_ ? 1 : 0);
    w.I32(raw_features_);
    std::string forest;
    if (forest_) {
      SEMMAP_ASSIGN_OR_RETURN(forest, forest_->Save());
    }
    w.Str(forest);
    return std::move(w).Take();
  }

  Status Load(const std::string& bytes) override {
    internal::ModelReader r(bytes, "crf.lbp");
    uint32_t version;
    SEMMAP_RETURN_IF_ERROR(r.Header("SMCL", 2, &version));
    CrfModel m;
    int32_t form = 0, mode = 0, iters = 0;
    std::vector<float> nm, ns, em, es, wf;
    LbpParams lbp;
    SEMMAP_RETURN_IF_ERROR(r.I32(&m.c));
    SEMMAP_RETURN_IF_ERROR(r.I32(&m.d));
    SEMMAP_RETURN_IF_ERROR(r.I32(&m.f));
    SEMMAP_RETURN_IF_ERROR(r.I32(&form));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&nm));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&ns));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&em));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&es));
    SEMMAP_RETURN_IF_ERROR(r.Floats(&wf));
    SEMMAP_RETURN_IF_ERROR(r.I32(&mode));
    SEMMAP_RETURN_IF_ERROR(r.F32(&lbp.damping));
    SEMMAP_RETURN_IF_ERROR(r.F32(&lbp.tolerance));
    SEMMAP_RETURN_IF_ERROR(r.I32(&iters));
    int32_t unary_kind = 0, raw = 0;
    std::string forest_bytes;
    if (version >= 2) {
      SEMMAP_RETURN_IF_ERROR(r.I32(&unary_kind));
      SEMMAP_RETURN_IF_ERROR(r.I32(&raw));
      SEMMAP_RETURN_IF_ERROR(r.Str(&forest_bytes));
    }
    SEMMAP_RETURN_IF_ERROR(r.Done());
    std::unique_ptr<UnaryModel> forest;
    if (unary_kind == 1) {
      forest = MakeRandomForest(p_.forest);
      SEMMAP_RETURN_IF_ERROR(forest->Load(forest_bytes));
      if (forest->num_classes() != m.c || forest->num_features() != raw)
        return Status::DataLoss("crf.lbp: the forest does not match the model's sizes");
    } else if (unary_kind != 0) {
      return Status::DataLoss("crf.lbp: bad unary kind in the model bytes");
    }
    // Bounded before the sizes below are computed from them (int arithmetic).
    if (form < 0 || form > 2 || mode < 0 || mode > 1 || m.c < 2 || m.c > 1000 || m.d < 1 ||
        m.d > (1 << 16) || m.f < 0 || m.f > (1 << 16) || iters < 0 || iters > 1000)
      return Status::DataLoss("crf.lbp: bad header fields in the model bytes");
    m.form = static_cast<PairwiseForm>(form);
    lbp.mode = static_cast<LbpMode>(mode);
    lbp.max_iterations = iters;
    if (static_cast<int>(nm.size()) != m.d || ns.size() != nm.size() ||
        static_cast<int>(em.size()) != m.f || es.size() != em.size() || wf.size() != m.size())
      return Status::DataLoss("crf.lbp: inconsistent sizes in the model bytes");
    m.node_mean = Eigen::Map<Eigen::VectorXf>(nm.data(), m.d);
    m.node_scale = Eigen::Map<Eigen::VectorXf>(ns.data(), m.d);
    m.edge_mean = Eigen::Map<Eigen::VectorXf>(em.data(), m.f);
    m.edge_scale = Eigen::Map<Eigen::VectorXf>(es.data(), m.f);
    m.w.assign(wf.begin(), wf.end());
    raw_features_ = forest ? raw : m.d;
    if (forest && m.d != m.c) return Status::DataLoss("crf.lbp: forest unaries need D = C");
    m_ = std::move(m);
    forest_ = std::move(forest);
    p_.lbp = lbp;
    return Status::Ok();
  }

 private:
  // Regularizer 0.5 * l2 * ||w||^2 over all weights except the node biases.
  double Regularize(const CrfModel& m, const double* w, double* g) const {
    double r = 0;
    for (size_t k = 0; k < m.size(); ++k) {
      const bool node_bias = k < m.v_offset() && (k % (m.d + 1)) == static_cast<size_t>(m.d);
      if (node_bias) continue;
      r += 0.5 * p_.l2 * w[k] * w[k];
      g[k] += p_.l2 * w[k];
    }
    return r;
  }

  // Lang et al.: maximize sum_i w_{y_i} log P(y_i | y_{MB_i}, x), the node conditionals given
  // the true neighbour labels (Besag's pseudo-likelihood), with L-BFGS.
  Status TrainPseudoLikelihood(const std::vector<Prepared>& prep, CrfModel* m) const {
    double total_w = 0;
    for (const auto& p : prep)
      for (float w : p.weight) total_w += w;
    if (total_w <= 0) return Status::InvalidArgument("crf.lbp: no labelled training nodes");
    const int c = m->c, d = m->d, f = m->f;
    const bool fixed_unary = p_.unary == CrfUnary::kForest && p_.unit_unary;
    auto objective = [&](const Eigen::VectorXd& x, Eigen::VectorXd& grad) -> double {
      std::vector<Eigen::VectorXd> g(internal::kThreads, Eigen::VectorXd::Zero(x.size()));
      std::vector<double> fx(internal::kThreads, 0.0);
      for (const auto& p : prep) {
        const Scene& s = *p.scene;
        const Graph& gr = s.graph;
        ParallelFor(gr.num_nodes, kThreads, 1024, [&](long long b, long long e, int part) {
          Eigen::VectorXd score(c), pv(m->num_pairs());
          double* gp = g[part].data();
          for (long long i = b; i < e; ++i) {
            const int y = s.labels[i];
            if (y < 0) continue;
            const double wt = p.weight[i];
            for (int a = 0; a < c; ++a) {
              double z = 0;
              for (int k = 0; k <= d; ++k) z += x[a * (d + 1) + k] * p.node_design(i, k);
              score[a] = z;
            }
            for (int k = gr.offsets[i]; k < gr.offsets[i + 1]; ++k) {
              const int j = gr.adjacent[k];
              const int yj = s.labels[j];
              if (yj < 0) continue;
              const int edge = gr.edge_of[k];
              for (int a = 0; a < c; ++a) {
                const int pr = m->pair(a, yj);
                if (pr < 0) continue;
                double z = 0;
                const size_t off = m->v_offset() + static_cast<size_t>(pr) * (f + 1);
                for (int q = 0; q <= f; ++q) z += x[off + q] * p.edge_design(edge, q);
                score[a] += z;
              }
            }
            const double mx = score.maxCoeff();
            const double lse = mx + std::log((score.array() - mx).exp().sum());
            fx[part] += wt * (lse - score[y]);
            for (int a = 0; a < c; ++a) {
              const double ga = wt * (std::exp(score[a] - lse) - (a == y ? 1.0 : 0.0));
              for (int k = 0; k <= d; ++k) gp[a * (d + 1) + k] += ga * p.node_design(i, k);
              for (int k = gr.offsets[i]; k < gr.offsets[i + 1]; ++k) {
                const int yj = s.labels[gr.adjacent[k]];
                if (yj < 0) continue;
                const int pr = m->pair(a, yj);
                if (pr < 0) continue;
                const size_t off = m->v_offset() + static_cast<size_t>(pr) * (f + 1);
                for (int q = 0; q <= f; ++q) gp[off + q] += ga * p.edge_design(gr.edge_of[k], q);
              }
            }
          }
        });
      }
      grad = (g[0] + g[1]) / total_w;
      double value = (fx[0] + fx[1]) / total_w;
      value += Regularize(*m, x.data(), grad.data());
      // Fixed node weights: their gradient is zero, so L-BFGS never moves them.
      if (fixed_unary) grad.head(m->v_offset()).setZero();
      return value;
    };
    LBFGSpp::LBFGSParam<double> param;
    param.max_iterations = std::max(1, p_.lbfgs_iterations);
    param.epsilon = 1e-6;
    param.epsilon_rel = 1e-6;
    param.max_linesearch = 40;
    LBFGSpp::LBFGSSolver<double> solver(param);
    Eigen::VectorXd x = Eigen::VectorXd::Zero(m->size());
    if (fixed_unary)
      for (size_t k = 0; k < m->v_offset(); ++k) x[k] = m->w[k];
    double fx = 0;
    try {
      solver.minimize(objective, x, fx);
    } catch (const std::exception&) {
      // The line search failed to improve further; x holds the best point reached.
    }
    if (!x.allFinite()) return Status::Internal("crf.lbp: pseudo-likelihood training diverged");
    m->w.assign(x.data(), x.data() + x.size());
    return Status::Ok();
  }

  // Recognizing Point Clouds eq. 4-9: gradient = regularizer + expected - empirical feature
  // counts, the expectations from LBP marginals; mini-batch SGD with eta_j = eta_0 / (1 + j/p).
  Status TrainSgd(const std::vector<Prepared>& prep, CrfModel* m) const {
    const int c = m->c, d = m->d, f = m->f;
    const int p_count = static_cast<int>(prep.size());
    const int batch = std::clamp(p_.sgd_batch, 1, p_count);
    if (!(p_.sgd_eta0 > 0)) return Status::InvalidArgument("crf.lbp: sgd_eta0 must be > 0");
    long long step = 0;
    Eigen::VectorXd grad(m->size());
    for (int epoch = 0; epoch < std::max(1, p_.sgd_epochs); ++epoch) {
      for (int start = 0; start < p_count; start += batch) {
        grad.setZero();
        const int end = std::min(p_count, start + batch);
        for (int ex = start; ex < end; ++ex) {
          const Prepared& p = prep[ex];
          const Scene& s = *p.scene;
          double total_w = 0;
          for (float w : p.weight) total_w += w;
          if (total_w <= 0) continue;
          const Matrix unary = internal::NodeLogPotentials(*m, p.node_design);
          internal::LinearEdgeLogPotentials pair(m, &p.edge_design);
          Matrix edge_beliefs;
          SEMMAP_ASSIGN_OR_RETURN(LbpResult r,
                                  RunLbp(unary, s.graph, pair, p_.training_lbp, &edge_beliefs));
          Eigen::VectorXd gex = Eigen::VectorXd::Zero(m->size());
          for (int i = 0; i < s.graph.num_nodes; ++i) {
            const int y = s.labels[i];
            if (y < 0) continue;
            for (int a = 0; a < c; ++a) {
              const double ga = p.weight[i] * (r.beliefs(i, a) - (a == y ? 1.0 : 0.0));
              for (int k = 0; k <= d; ++k) gex[a * (d + 1) + k] += ga * p.node_design(i, k);
            }
          }
          std::vector<double> gp(m->num_pairs());
          for (size_t e = 0; e < s.graph.edges.size(); ++e) {
            const auto [u, v] = s.graph.edges[e];
            const int yu = s.labels[u], yv = s.labels[v];
            if (yu < 0 || yv < 0) continue;
            const double we = 0.5 * (p.weight[u] + p.weight[v]);
            std::fill(gp.begin(), gp.end(), 0.0);
            for (int a = 0; a < c; ++a)
              for (int b = 0; b < c; ++b) {
                const int pr = m->pair(a, b);
                if (pr >= 0) gp[pr] += edge_beliefs(e, a * c + b);
              }
            const int py = m->pair(yu, yv);
            if (py >= 0) gp[py] -= 1.0;
            for (int pr = 0; pr < m->num_pairs(); ++pr) {
              if (gp[pr] == 0) continue;
              const size_t off = m->v_offset() + static_cast<size_t>(pr) * (f + 1);
              for (int q = 0; q <= f; ++q) gex[off + q] += we * gp[pr] * p.edge_design(e, q);
            }
          }
          gex /= total_w;
          Regularize(*m, m->w.data(), gex.data());
          grad += gex;
        }
        const double eta = p_.sgd_eta0 / (1.0 + static_cast<double>(step) / p_count);
        for (size_t k = 0; k < m->size(); ++k) m->w[k] -= eta / (end - start) * grad[k];
        ++step;
      }
    }
    for (double v : m->w)
      if (!std::isfinite(v))
        return Status::Internal("crf.lbp: SGD training diverged (lower sgd_eta0)");
    return Status::Ok();
  }

  PairwiseCrfParams p_;
  CrfModel m_;
  int raw_features_ = 0;                // columns of scene.features
  std::unique_ptr<UnaryModel> forest_;  // kForest
};

}  // namespace

std::unique_ptr<Backend> MakePairwiseCrf(const PairwiseCrfParams& params) {
  return std::make_unique<PairwiseCrf>(params);
}

const ParamSet<CrfLbpOptions>& CrfLbpParamSet() {
  static const ParamSet<CrfLbpOptions>* params = [] {
    using O = CrfLbpOptions;
    auto* p = new ParamSet<O>();
    p->AddEnum(
         "crf_form", &O::crf_form,
         {{"associative", PairwiseForm::kAssociative},
          {"potts", PairwiseForm::kPotts},
          {"full", PairwiseForm::kFull}},
         "Edge potentials: one equal-label weight vector per label (associative, Lang eq. 4), "
         "one for all labels (potts) or one per label pair (full, RPC eq. 1)")
        .AddEnum("crf_training", &O::crf_training,
                 {{"pl", CrfTraining::kPseudoLikelihood}, {"sgd", CrfTraining::kSgdLbp}},
                 "Training: pseudo-likelihood with L-BFGS (pl) or SGD on LBP marginals (sgd)")
        .Add("crf_l2", &O::crf_l2,
             "Weight of the L2 penalty on the CRF weights (per-node mean loss)",
             ParamRange::AtLeast(0))
        .Add("lbp_iterations", &O::lbp_iterations,
             "Most message updates of loopy belief propagation at inference, in sweeps",
             ParamRange::Between(1, 1000))
        .AddEnum(
            "crf_unary", &O::crf_unary,
            {{"features", CrfNodePotential::kFeatures},
             {"forest", CrfNodePotential::kForest},
             {"forest_fixed", CrfNodePotential::kForestFixed}},
            "Node potentials: log-linear in the node features (features), in a forest's "
            "log-probabilities (forest), or those log-probabilities as they are (forest_fixed)")
        .Add("crf_pairwise_scale", &O::crf_pairwise_scale,
             "Factor on the learned edge potentials at inference (1: as learned)",
             ParamRange::Between(0, 100))
        .AddEnum("lbp_mode", &O::lbp_mode,
                 {{"sum", LbpMode::kSumProduct}, {"max", LbpMode::kMaxProduct}},
                 "Inference: sum-product (marginals) or max-product (MAP labelling)");
    DeclareLearnClassWeightParam(p);
    DeclareForestParams(p);
    return p;
  }();
  return *params;
}

PairwiseCrfParams ToPairwiseCrfParams(const CrfLbpOptions& o) {
  PairwiseCrfParams p;
  p.form = o.crf_form;
  p.training = o.crf_training;
  p.l2 = static_cast<float>(o.crf_l2);
  p.class_weight_power = static_cast<float>(o.learn_class_weight_power);
  p.lbp.max_iterations = o.lbp_iterations;
  p.lbp.mode = o.lbp_mode;
  p.unary = o.crf_unary == CrfNodePotential::kFeatures ? CrfUnary::kFeatures : CrfUnary::kForest;
  p.unit_unary = o.crf_unary == CrfNodePotential::kForestFixed;
  p.forest = ToRandomForestParams(o);
  p.pairwise_scale = static_cast<float>(o.crf_pairwise_scale);
  return p;
}

}  // namespace semmap::classifier
