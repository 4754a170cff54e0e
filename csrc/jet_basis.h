// The monomial basis of an n-jet, shared by the forward fit, its backward pass and the normal
// formula. Internal header (graphfit::detail).
//
// A jet of order n is the bivariate polynomial f(x, y) = sum_{a + b <= n} beta_ab x^a y^b with
// (n + 1)(n + 2) / 2 coefficients. Coefficients are stored in the order of the paper (eq. 1),
// by degree and then by the power of y:
//     1, x, y, x^2, xy, y^2, x^3, x^2 y, x y^2, y^3, ...
// so that beta[1] = beta_10 and beta[2] = beta_01 are the slopes at the origin.
//
// Inside the kernels a polynomial is held as a coefficient grid C with C(a, b) = beta_ab (zero for
// a + b > n), so that derivatives are grids too (d/du: C_u(a - 1, b) = a C(a, b)) and one routine
// evaluates values, slopes and curvatures alike.
#pragma once

#include <Eigen/Dense>

namespace graphfit::detail {

constexpr int kMaxJetOrder = 4;
constexpr int kMinJetOrder = 1;
constexpr int kGridSize = kMaxJetOrder + 1;

constexpr int coefficient_count(int order) { return (order + 1) * (order + 2) / 2; }

// Position of the monomial x^a y^b in the coefficient vector.
constexpr int monomial_index(int x_power, int y_power) {
  const int degree = x_power + y_power;
  return degree * (degree + 1) / 2 + y_power;
}

using CoefficientGrid = Eigen::Matrix<double, kGridSize, kGridSize>;

// Grid of d/du (with_respect_to_u) or d/dv of the polynomial held in `grid`.
inline CoefficientGrid derivative_grid(const CoefficientGrid& grid, bool with_respect_to_u) {
  CoefficientGrid result = CoefficientGrid::Zero();
  for (int a = 0; a < kGridSize; ++a) {
    for (int b = 0; b < kGridSize; ++b) {
      if (with_respect_to_u && a > 0) result(a - 1, b) = a * grid(a, b);
      if (!with_respect_to_u && b > 0) result(a, b - 1) = b * grid(a, b);
    }
  }
  return result;
}

// Zeroes the entries of `grid` above the total degree `order`.
inline void truncate_grid(CoefficientGrid& grid, int order) {
  for (int a = 0; a < kGridSize; ++a) {
    for (int b = 0; b < kGridSize; ++b) {
      if (a + b > order) grid(a, b) = 0.0;
    }
  }
}

}  // namespace graphfit::detail
