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

// One monomial x^a y^b of a jet and its position in the coefficient vector.
struct Monomial {
  int index;
  int x_power;
  int y_power;
  constexpr int degree() const { return x_power + y_power; }
};

// The monomials of total degree <= order in coefficient order, the one loop over a jet's basis:
//     for (const Monomial m : monomials(order)) ...
class Monomials {
 public:
  class Iterator {
   public:
    constexpr explicit Iterator(Monomial monomial) : current_(monomial) {}
    constexpr Monomial operator*() const { return current_; }
    // Next power of y within the degree (x^a y^b -> x^(a-1) y^(b+1)), then x^(d+1).
    constexpr Iterator& operator++() {
      ++current_.index;
      if (current_.x_power == 0) {
        current_ = {current_.index, current_.y_power + 1, 0};
      } else {
        --current_.x_power;
        ++current_.y_power;
      }
      return *this;
    }
    constexpr bool operator==(const Iterator& other) const {
      return current_.index == other.current_.index;
    }

   private:
    Monomial current_;
  };

  constexpr explicit Monomials(int order) : order_(order) {}
  constexpr Iterator begin() const { return Iterator({0, 0, 0}); }
  constexpr Iterator end() const { return Iterator({coefficient_count(order_), 0, 0}); }

 private:
  int order_;
};

constexpr Monomials monomials(int order) { return Monomials(order); }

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
