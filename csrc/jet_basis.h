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
// a + b > n). Given the power matrices U(i, a) = u_i^a and V(i, b) = v_i^b of P points, its values
// at all points are the row sums of (U C) .* V: one small matrix product instead of a loop over
// monomials, and derivatives are grids too (d/du: C_u(a - 1, b) = a C(a, b)).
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
using PowerMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic>;
using PointValues = Eigen::VectorXd;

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

// Values at every point of the polynomial held in `grid`, whose degree is at most `order`.
// u_powers, v_powers: (P, >= order + 1), column p holds the p-th power of each point's coordinate.
inline PointValues evaluate_grid(const CoefficientGrid& grid, int order, const PowerMatrix& u_powers,
                                 const PowerMatrix& v_powers) {
  const int n = order + 1;
  return ((u_powers.leftCols(n) * grid.topLeftCorner(n, n)).cwiseProduct(v_powers.leftCols(n)))
      .rowwise()
      .sum();
}

}  // namespace graphfit::detail
