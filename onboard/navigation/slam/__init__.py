"""2-D SLAM for the Mecanum base: FastSLAM 2.0 over line-corner landmarks with a scan-matched
proposal, and a log-odds occupancy grid along the best particle (docs/slam.md).

Modules: ``geometry`` (SE(2) helpers), ``noise`` (the seeded odometry noise model used to make
odometry from corrected logs), ``landmarks`` (split-and-merge line segments → corner and endpoint
landmarks), ``ekf`` (the 2×2 landmark EKF, N_eff, resampling), ``grid`` (occupancy grid),
``scanmatch`` (scan-to-map matching), ``fastslam`` (the filter), ``metrics`` (ATE, relation
errors), ``mapio`` (map_server, TUM and picture files), ``replay`` (running a log).
"""
