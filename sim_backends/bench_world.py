"""``python -m sim_backends.bench_world``: physics speed of the pybullet Mecanum world.

Prints physics steps per second and the real-time factor, for one long ``step`` call and for
the pattern of a control loop at ``--rate`` Hz (goals, wheel states, IMU and pose each period).
"""

from __future__ import annotations

import argparse
import time

from onboard.control.mecanum import body_to_wheel_speeds
from sim_backends.mecanum_world import MecanumWorld, MecanumWorldConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated time per pattern (s)")
    parser.add_argument("--rate", type=float, default=100.0, help="control pattern rate (Hz)")
    args = parser.parse_args()
    config = MecanumWorldConfig()
    steps = args.seconds / config.physics_dt
    with MecanumWorld(config) as world:
        world.set_wheel_goals(body_to_wheel_speeds(0.2, 0.1, 0.3, config.geometry))
        t0 = time.perf_counter()
        world.step(args.seconds)
        one = time.perf_counter() - t0
    with MecanumWorld(config) as world:
        goals = body_to_wheel_speeds(0.2, 0.1, 0.3, config.geometry)
        period = 1.0 / args.rate
        t0 = time.perf_counter()
        for _ in range(int(args.seconds * args.rate)):
            world.set_wheel_goals(goals)
            world.step(period)
            world.wheel_states()
            world.imu()
            world.pose()
        loop = time.perf_counter() - t0
    print(f"physics dt {config.physics_dt * 1e3:.1f} ms, {args.seconds:g} s simulated per pattern")
    print(f"one step() call:        {steps / one:9.0f} steps/s, real-time factor {args.seconds / one:6.1f}")
    print(f"{args.rate:g} Hz control pattern: {steps / loop:9.0f} steps/s, real-time factor {args.seconds / loop:6.1f}")


if __name__ == "__main__":
    main()
