# kf-service configured as exactly the paper's filter:
#   Ashikuzzaman, Jafarpisheh et al., "Fast and Robust Localization of Surgical Array
#   using Kalman Filter" (the simulated-dataset parameters, Section 4).
# One constant-acceleration Kalman filter per fiducial, state [p, v, a] per axis; nothing
# else: no spike gate, no occlusion tests, no pose, no adaptive noise. Use it to rerun
# the paper through the real daemon:
#   kf-service --config deploy/paper.yaml
# How each number is read from the paper is explained in docs/method.md.

filter:
  # Process-noise model. `paper`: Q = q·I on each axis's [p, v, a] block, the same for
  # every frame interval, as the paper prints it. (Other models: white_jerk, adaptive.)
  model: paper
  # q of Q = q·I, in mm² for p, (mm/s)² for v, (mm/s²)² for a (the paper uses one
  # number for all three). The paper says "variance 0.001 mm²"; only reading 0.001 as a
  # standard deviation (q = 0.001² = 1e-6) reproduces its table. Default 1e-6.
  q: 1.0e-6
  # Measurement-noise variance R per axis x, y, z, mm²: standard deviations of
  # 0.15, 0.15 and 0.21 mm (the paper's "variance" figures, which its raw MSE column
  # shows are standard deviations). Default [0.0225, 0.0225, 0.0441].
  r_mm2: [0.0225, 0.0225, 0.0441]
  # Initial covariance diagonal for [p, v, a] of each axis, in mm², (mm/s)², (mm/s²)²,
  # set when a fiducial is first seen (p = measurement, v = a = 0). The paper's P0 = I.
  # Default [1.0, 1.0, 1.0].
  p0_diag: [1.0, 1.0, 1.0]
  # The paper has no outlier gate: every measurement is used. Written out (rather than
  # left to the default, which is also off for model `paper`) so it cannot drift.
  gate:
    enabled: false
  # Nor does it detect occlusions or fit a pose: off, for the same reason.
  occlusion:
    enabled: false

# The remaining sections are the service's, not the paper's; their defaults apply.
# Listed here (commented out) for reference:
#
# alerts:
#   missing_after_frames: 2   # frames a fiducial may be unseen before `missing` (default 2)
#   lost_after_frames: 40     # unseen frames after which `lost`: the filter restarts (default 40)
#   stale_after_s: 0.1        # seconds without any frame of an array before `stale`, s
# zenoh:
#   mode: peer                # peer | client
#   listen: []                # endpoints to listen on, e.g. ["tcp/0.0.0.0:7447"]
#   connect: []               # endpoints to connect to
#   multicast_scouting: true  # find peers on the LAN by multicast
#   low_latency: false        # Zenoh's low-latency unicast transport
#   config_file: null         # a Zenoh JSON5 config, relative to this file
#   prefix: kf                # key prefix: {prefix}/raw/..., {prefix}/filtered/...
# metrics:
#   port: 9464                # Prometheus HTTP port (0 = any free port)
#   bind: 0.0.0.0             # address the metrics server binds
