#include "semmap/classifier/calibration.h"

#include <algorithm>
#include <cmath>
#include <exception>
#include <limits>

#include <LBFGS.h>

#include "fast_exp.h"
#include "parallel.h"

namespace semmap::classifier {
namespace {

// The fitting rows: log-probabilities (floored) and labels, at most kCalibrationMaxRows.
struct FitRows {
  Eigen::MatrixXd z;  // rows x classes
  std::vector<int> y;
};

// Mean NLL of softmax(a * z + b) and, when `grad` is given, its gradient over [a, b].
double Nll(const FitRows& d, const Eigen::VectorXd& a, const Eigen::VectorXd& b,
           Eigen::VectorXd* grad) {
  const Eigen::Index n = d.z.rows(), c = d.z.cols();
  double sum = 0;
  if (grad) grad->setZero(2 * c);
  Eigen::VectorXd s(c);
  for (Eigen::Index i = 0; i < n; ++i) {
    for (Eigen::Index k = 0; k < c; ++k) s[k] = a[k] * d.z(i, k) + b[k];
    const double mx = s.maxCoeff();
    double z = 0;
    for (Eigen::Index k = 0; k < c; ++k) z += std::exp(s[k] - mx);
    const double lse = mx + std::log(z);
    const int y = d.y[static_cast<size_t>(i)];
    sum += lse - s[y];
    if (grad) {
      for (Eigen::Index k = 0; k < c; ++k) {
        const double g = std::exp(s[k] - lse) - (k == y ? 1.0 : 0.0);
        (*grad)[k] += g * d.z(i, k);
        (*grad)[c + k] += g;
      }
    }
  }
  if (grad) *grad /= static_cast<double>(n);
  return sum / static_cast<double>(n);
}

double TemperatureNll(const FitRows& d, double t) {
  const Eigen::Index c = d.z.cols();
  return Nll(d, Eigen::VectorXd::Constant(c, 1.0 / t), Eigen::VectorXd::Zero(c), nullptr);
}

}  // namespace

const char* CalibrationKindName(CalibrationKind kind) {
  switch (kind) {
    case CalibrationKind::kNone:
      return "none";
    case CalibrationKind::kTemperature:
      return "temperature";
    case CalibrationKind::kVector:
      return "vector";
  }
  return "none";
}

StatusOr<CalibrationKind> CalibrationKindFromName(const std::string& name) {
  for (CalibrationKind k :
       {CalibrationKind::kNone, CalibrationKind::kTemperature, CalibrationKind::kVector})
    if (name == CalibrationKindName(k)) return k;
  return Status::InvalidArgument("calibration must be none, temperature or vector (got '" + name +
                                 "')");
}

Status Calibration::Validate(int num_classes) const {
  switch (kind) {
    case CalibrationKind::kNone:
      return Status::Ok();
    case CalibrationKind::kTemperature:
      if (!std::isfinite(temperature) || temperature < 1e-3 || temperature > 1e3)
        return Status::InvalidArgument("calibration.temperature must be in [0.001, 1000] (got " +
                                       std::to_string(temperature) + ")");
      return Status::Ok();
    case CalibrationKind::kVector:
      if (scale.size() != static_cast<size_t>(num_classes) ||
          bias.size() != static_cast<size_t>(num_classes))
        return Status::InvalidArgument(
            "calibration.scale and calibration.bias must hold one value per class (" +
            std::to_string(num_classes) + "; got " + std::to_string(scale.size()) + " and " +
            std::to_string(bias.size()) + ")");
      for (size_t k = 0; k < scale.size(); ++k)
        if (!std::isfinite(scale[k]) || !std::isfinite(bias[k]))
          return Status::InvalidArgument("calibration.scale / bias of class " + std::to_string(k) +
                                         " must be finite");
      return Status::Ok();
  }
  return Status::InvalidArgument("calibration: unknown kind");
}

void Calibration::Apply(Matrix* p) const {
  if (kind == CalibrationKind::kNone) return;
  const Eigen::Index c = p->cols();
  Eigen::ArrayXf a(c), b = Eigen::ArrayXf::Zero(c);
  for (Eigen::Index k = 0; k < c; ++k) {
    const size_t u = static_cast<size_t>(k);
    a[k] = kind == CalibrationKind::kTemperature ? static_cast<float>(1.0 / temperature)
                                                 : static_cast<float>(scale[u]);
    if (kind == CalibrationKind::kVector) b[k] = static_cast<float>(bias[u]);
  }
  const float floor = static_cast<float>(kCalibrationLogFloor);
  // Rows in two fixed halves (each row's result depends on that row only). Per half: the log of
  // the whole block (Eigen's vectorized log), the affine map and each row's maximum subtracted
  // (so that exp cannot overflow or underflow the largest term), one vectorized exp over the
  // block, and the normalization.
  ParallelFor(
      static_cast<long long>(p->rows()), internal::kThreads, internal::kMinParallel,
      [&](long long r0, long long r1, int /*part*/) {
        const Eigen::Index rows = static_cast<Eigen::Index>(r1 - r0);
        float* data = p->data() + static_cast<Eigen::Index>(r0) * c;
        Eigen::Map<Eigen::Array<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>> block(
            data, rows, c);
        block = block.max(floor).log();
        for (Eigen::Index i = 0; i < rows; ++i) {
          auto row = block.row(i);
          row = row * a.transpose() + b.transpose();
          row -= row.maxCoeff();
        }
        internal::ExpInPlace(data, static_cast<size_t>(rows * c));
        for (Eigen::Index i = 0; i < rows; ++i) block.row(i) /= block.row(i).sum();
      });
}

StatusOr<CalibrationFit> FitCalibration(const Matrix& probabilities, std::span<const int> labels,
                                        CalibrationKind kind) {
  const Eigen::Index c = probabilities.cols();
  if (static_cast<size_t>(probabilities.rows()) != labels.size() || c < 1)
    return Status::InvalidArgument("calibration: " + std::to_string(probabilities.rows()) +
                                   " probability rows but " + std::to_string(labels.size()) +
                                   " labels");
  std::vector<size_t> labelled;
  for (size_t i = 0; i < labels.size(); ++i) {
    if (labels[i] >= c)
      return Status::InvalidArgument("calibration: label " + std::to_string(labels[i]) +
                                     " of row " + std::to_string(i) + " must be < " +
                                     std::to_string(c));
    if (labels[i] >= 0) labelled.push_back(i);
  }
  if (labelled.empty())
    return Status::InvalidArgument("calibration: no held-out row has a class to fit on");
  FitRows d;
  const size_t n = std::min(labelled.size(), kCalibrationMaxRows);
  d.z.resize(static_cast<Eigen::Index>(n), c);
  d.y.resize(n);
  for (size_t r = 0; r < n; ++r) {
    // Even stride over the labelled rows (all of them when they fit).
    const size_t i = labelled[r * labelled.size() / n];
    for (Eigen::Index k = 0; k < c; ++k)
      d.z(static_cast<Eigen::Index>(r), k) =
          std::log(std::max(static_cast<double>(probabilities(static_cast<Eigen::Index>(i), k)),
                            kCalibrationLogFloor));
    d.y[r] = labels[i];
  }
  CalibrationFit fit;
  fit.rows = n;
  fit.nll_before = TemperatureNll(d, 1.0);
  fit.nll_after = fit.nll_before;
  if (kind == CalibrationKind::kNone) return fit;

  // Golden-section search over u = log T.
  const double phi = (std::sqrt(5.0) - 1.0) / 2.0;
  double lo = std::log(1e-2), hi = std::log(1e2);
  double x1 = hi - phi * (hi - lo), x2 = lo + phi * (hi - lo);
  double f1 = TemperatureNll(d, std::exp(x1)), f2 = TemperatureNll(d, std::exp(x2));
  while (hi - lo > 1e-5) {
    if (f1 <= f2) {
      hi = x2;
      x2 = x1;
      f2 = f1;
      x1 = hi - phi * (hi - lo);
      f1 = TemperatureNll(d, std::exp(x1));
    } else {
      lo = x1;
      x1 = x2;
      f1 = f2;
      x2 = lo + phi * (hi - lo);
      f2 = TemperatureNll(d, std::exp(x2));
    }
  }
  const double t = std::exp(0.5 * (lo + hi));
  fit.calibration.kind = CalibrationKind::kTemperature;
  fit.calibration.temperature = t;
  fit.nll_after = TemperatureNll(d, t);
  if (kind == CalibrationKind::kTemperature) return fit;

  constexpr double kPull = 1e-3;
  const double a0 = 1.0 / t;
  auto objective = [&](const Eigen::VectorXd& x, Eigen::VectorXd& grad) {
    const Eigen::VectorXd a = x.head(c), b = x.tail(c);
    double f = Nll(d, a, b, &grad);
    for (Eigen::Index k = 0; k < c; ++k) {
      f += 0.5 * kPull * ((a[k] - a0) * (a[k] - a0) + b[k] * b[k]);
      grad[k] += kPull * (a[k] - a0);
      grad[c + k] += kPull * b[k];
    }
    return f;
  };
  LBFGSpp::LBFGSParam<double> param;
  param.max_iterations = 200;
  param.epsilon = 1e-7;
  param.epsilon_rel = 1e-7;
  param.max_linesearch = 40;
  LBFGSpp::LBFGSSolver<double> solver(param);
  Eigen::VectorXd x(2 * c);
  x.head(c).setConstant(a0);
  x.tail(c).setZero();
  double fx = 0;
  try {
    solver.minimize(objective, x, fx);
  } catch (const std::exception&) {
    // The line search gave up: the last iterate is a descent point from the temperature's.
  }
  Calibration v;
  v.kind = CalibrationKind::kVector;
  v.scale.assign(x.data(), x.data() + c);
  v.bias.assign(x.data() + c, x.data() + 2 * c);
  const double after = Nll(d, x.head(c), x.tail(c), nullptr);
  if (!(after <= fit.nll_after) || !v.Validate(static_cast<int>(c)).ok()) {
    // Never worse than the temperature (a failed search keeps the temperature as a vector).
    v.scale.assign(static_cast<size_t>(c), a0);
    v.bias.assign(static_cast<size_t>(c), 0.0);
  } else {
    fit.nll_after = after;
  }
  fit.calibration = std::move(v);
  return fit;
}

}  // namespace semmap::classifier
