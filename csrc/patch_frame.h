// Centring, scaling and PCA rotation of one kNN patch (see KDTree::extract_patches for the
// convention). Internal header, computed in float64 whatever the input dtype.
#pragma once

#include <Eigen/Dense>

#include <cstdint>

namespace graphfit::detail {

// Flips `axis` so that its component of largest magnitude (the first on ties) is positive.
inline Eigen::Vector3d canonical_sign(const Eigen::Vector3d& axis) {
  Eigen::Index largest = 0;
  axis.cwiseAbs().maxCoeff(&largest);
  return axis(largest) < 0.0 ? Eigen::Vector3d(-axis) : axis;
}

// cloud: (N, 3) row-major; neighbors: k indices, the centre first. Writes patch (k, 3),
// rotation (3, 3) row-major and scale.
template <typename scalar_t, typename index_t>
void write_patch_frame(const scalar_t* cloud, const index_t* neighbors, int64_t k,
                       scalar_t* patch, scalar_t* rotation, scalar_t* scale) {
  using Eigen::Vector3d;
  const auto point = [&](int64_t j) {
    const scalar_t* p = cloud + 3 * static_cast<int64_t>(neighbors[j]);
    return Vector3d(p[0], p[1], p[2]);
  };
  const Vector3d center = point(0);
  Vector3d mean = Vector3d::Zero();
  double radius_squared = 0.0;
  for (int64_t j = 0; j < k; ++j) {
    const Vector3d offset = point(j) - center;
    mean += offset;
    radius_squared = std::max(radius_squared, offset.squaredNorm());
  }
  mean /= static_cast<double>(k);

  Eigen::Matrix3d frame = Eigen::Matrix3d::Identity();
  double radius = 1.0;
  if (radius_squared > 0.0) {
    radius = std::sqrt(radius_squared);
    Eigen::Matrix3d covariance = Eigen::Matrix3d::Zero();
    for (int64_t j = 0; j < k; ++j) {
      const Vector3d centered = point(j) - center - mean;
      covariance.noalias() += centered * centered.transpose();
    }
    // Eigenvalues come in increasing order: column 0 is the normal direction.
    const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> solver(covariance);
    const Vector3d first_axis = canonical_sign(solver.eigenvectors().col(2));
    const Vector3d normal_axis = canonical_sign(solver.eigenvectors().col(0));
    frame.col(0) = first_axis;
    frame.col(1) = normal_axis.cross(first_axis);
    frame.col(2) = normal_axis;
  }
  for (int64_t j = 0; j < k; ++j) {
    const Vector3d local = frame.transpose() * (point(j) - center) / radius;
    for (int d = 0; d < 3; ++d) patch[3 * j + d] = static_cast<scalar_t>(local(d));
  }
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) rotation[3 * r + c] = static_cast<scalar_t>(frame(r, c));
  }
  *scale = static_cast<scalar_t>(radius);
}

}  // namespace graphfit::detail
