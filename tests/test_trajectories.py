"""Reference trajectories: start at rest at the origin, derivatives match the pose."""

import math

import numpy as np
import pytest

from onboard.control.trajectories import Circle, FigureEight, Line, RoundedSquare, make_trajectory

ALL = [Line(), Circle(), FigureEight(), RoundedSquare(), FigureEight(heading="tangent"), Circle(heading="tangent")]


@pytest.mark.parametrize("traj", ALL, ids=lambda t: f"{type(t).__name__}-{t.heading}")
def test_velocity_is_the_derivative_of_the_pose(traj) -> None:
    h = 1e-5
    for t in np.linspace(0.05, traj.duration - 0.1, 200):
        a, b = traj.at(t - h), traj.at(t + h)
        numeric = (b.pose - a.pose) / (2 * h)
        numeric[2] = ((b.pose[2] - a.pose[2] + math.pi) % (2 * math.pi) - math.pi) / (2 * h)
        assert np.allclose(numeric, traj.at(t).velocity, atol=1e-4), t


@pytest.mark.parametrize("traj", ALL, ids=lambda t: f"{type(t).__name__}-{t.heading}")
def test_starts_at_rest_at_the_origin(traj) -> None:
    ref = traj.at(0.0)
    assert np.allclose(ref.pose[:2], 0.0) and np.allclose(ref.velocity, 0.0)


def test_figure_eight_mean_speed_and_closure() -> None:
    f = FigureEight()
    assert f.mean_speed() == pytest.approx(0.30, abs=0.005)
    # One period after the ramp's half-time shift the path is back at the origin.
    assert np.allclose(f.at(f.period + f.ramp / 2).pose[:2], 0.0, atol=1e-9)
    # Crosses itself at the origin with the two lobes at x = ±a.
    xs = [f.at(t).pose[0] for t in np.linspace(0, f.period + 1, 2000)]
    assert max(xs) == pytest.approx(1.0, abs=1e-3) and min(xs) == pytest.approx(-1.0, abs=1e-3)


def test_rounded_square_is_closed_and_constant_speed() -> None:
    sq = RoundedSquare(side=2.0, corner_radius=0.5, speed=0.4)
    assert sq.perimeter == pytest.approx(4 * 1.0 + 2 * math.pi * 0.5)
    lap = sq.perimeter / sq.speed
    assert np.allclose(sq.at(lap + sq.ramp / 2).pose[:2], 0.0, atol=1e-9)
    speeds = [np.hypot(*sq.at(t).velocity[:2]) for t in np.linspace(2, lap, 300)]
    assert np.allclose(speeds, 0.4)
    xs = [sq.at(t).pose for t in np.linspace(2, lap, 500)]
    assert max(p[0] for p in xs) == pytest.approx(1.0, abs=1e-3)
    assert max(p[1] for p in xs) == pytest.approx(2.0, abs=1e-3)


def test_circle_radius() -> None:
    c = Circle(radius=0.7, speed=0.35)
    for t in np.linspace(2, 20, 50):
        x, y, _ = c.at(t).pose
        assert math.hypot(x, y - 0.7) == pytest.approx(0.7)


def test_make_trajectory_names_the_choices() -> None:
    assert isinstance(make_trajectory("line", speed=0.2), Line)
    with pytest.raises(ValueError, match="figure_eight"):
        make_trajectory("spiral")


@pytest.mark.parametrize("traj", [FigureEight(heading="tangent"), Circle(heading="tangent"),
                                  Line(direction=1.0, heading="tangent"), RoundedSquare(heading="tangent")],
                         ids=lambda t: type(t).__name__)
def test_tangent_heading_starts_along_theta0_without_a_step(traj) -> None:
    # The heading at t = 0 and just after must agree (no step for the robot at rest at θ₀ = 0).
    assert traj.at(0.0).pose[2] == pytest.approx(0.0)
    assert traj.at(1e-3).pose[2] == pytest.approx(0.0, abs=1e-9)
    assert traj.at(0.5).pose[2] == pytest.approx(0.0, abs=0.05)
    # and the heading follows the velocity afterwards
    ref = traj.at(5.0)
    assert math.atan2(ref.velocity[1], ref.velocity[0]) == pytest.approx(ref.pose[2])
