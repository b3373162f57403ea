"""Radius of curvature and lateral offset from the top-view lane polynomials.

The paper's eq. 6 is misprinted; the radius of curvature of x = f(y) is
R = (1 + f'(y)²)^(3/2) / |f''(y)| = (1 + (2Ay + B)²)^(3/2) / |2A|. It is evaluated at the bottom
row of the top view (nearest the vehicle), on the polynomial converted to metres first, because
the top view's pixels are not square.
"""

from __future__ import annotations

import math

from onboard.perception.lanes.ransac import Coefficients, polyval, to_metric


def radius_of_curvature(coeffs: Coefficients, y: float) -> float:
    """R = (1 + (2Ay + B)²)^(3/2) / |2A| in the units of the polynomial; inf for A = 0."""
    a, b, _ = coeffs
    if a == 0.0:
        return math.inf
    return (1.0 + (2.0 * a * y + b) ** 2) ** 1.5 / abs(2.0 * a)


def radius_of_curvature_m(coeffs_px: Coefficients, y_px: float, xm_per_px: float, ym_per_px: float) -> float:
    """Radius (m) of the top-view boundary x = A·y² + B·y + C (px) at top-view row y_px."""
    if xm_per_px <= 0 or ym_per_px <= 0:
        raise ValueError("radius_of_curvature_m: metres per pixel must be positive")
    return radius_of_curvature(to_metric(coeffs_px, xm_per_px, ym_per_px), y_px * ym_per_px)


def lateral_offset_m(
    left_px: Coefficients, right_px: Coefficients, y_px: float, vehicle_x_px: float, xm_per_px: float
) -> float:
    """Vehicle minus lane centre (m) at top-view row y_px; positive when the vehicle is right of the centre.

    vehicle_x_px: top-view column of the vehicle's centre line (the image centre column mapped to the top view).
    """
    centre = 0.5 * (float(polyval(left_px, y_px)) + float(polyval(right_px, y_px)))
    return (vehicle_x_px - centre) * xm_per_px


def lane_width_m(left_px: Coefficients, right_px: Coefficients, y_px: float, xm_per_px: float) -> float:
    """Horizontal distance (m) between the boundaries at top-view row y_px."""
    return (float(polyval(right_px, y_px)) - float(polyval(left_px, y_px))) * xm_per_px
