# kf-service — the operating-room configuration.
#
#   kf-service --config deploy/or.yaml
#
# Every value below is the built-in default (tests/unit/test_deploy_configs.py checks
# that this file and `ServiceConfig()` agree), so a key you delete keeps this value.
# Units are in the key names or the comments; frames are camera frames (5 ms at 200 fps).
# What the alerts and statuses mean for a navigation UI: docs/protocol.md. Why the
# filter's numbers are what they are: docs/method.md and docs/robustness.md.

filter:
  # Process-noise model. `adaptive` (default): the paper's filter while the array is
  # still, a white-jerk filter while it moves and a far faster one past that, chosen
  # once per array from the innovations of all its fiducials. `paper`: exactly the
  # paper (deploy/paper.yaml). `white_jerk`: one white-jerk filter with q_jerk_mm2_s5.
  # Default adaptive.
  model: adaptive
  # The paper's Q = q·I per axis block [p, v, a] (mm², (mm/s)², (mm/s²)²); used by
  # `paper` and by `adaptive` while still. Default 1.0e-6.
  q: 1.0e-6
  # Spectral density of the white-jerk model, mm²/s⁵ (model `white_jerk` only).
  # Default 1.0e4.
  q_jerk_mm2_s5: 1.0e4
  # Measurement-noise variance per axis x, y, z, mm² (std 0.15, 0.15, 0.21 mm: the
  # depth axis of a stereo tracker is noisier). Calibrate yours from a still
  # recording: `kf-report FILE.db --estimate-noise`. Default [0.0225, 0.0225, 0.0441].
  r_mm2: [0.0225, 0.0225, 0.0441]
  # Initial covariance diagonal for [p, v, a] when a fiducial is first seen
  # (p = the measurement, v = a = 0), mm², (mm/s)², (mm/s²)². Default [1.0, 1.0, 1.0].
  p0_diag: [1.0, 1.0, 1.0]

  adaptive:
    # White-jerk spectral density of the moving model, mm²/s⁵. Default 1.0e5.
    moving_q_jerk_mm2_s5: 1.0e5
    # Initial covariance of the moving model for [p, v, a], mm², (mm/s)², (mm/s²)²:
    # wide in v and a, so a restart on a moving array does not believe it is still.
    # Default [1.0, 1.0e4, 1.0e6].
    moving_p0_diag: [1.0, 1.0e4, 1.0e6]
    # Switch to the moving model when the smoothed, trimmed mean NIS of the still
    # model's fiducials (about 2.3 when still; 3 degrees of freedom) exceeds this.
    # Dimensionless. Default 6.0.
    enter_nis: 6.0
    # Weight of the newest frame in that NIS average (EWMA), and in the moving
    # model's (for the fast one), 0 < w ≤ 1. Default 0.3.
    smoothing: 0.3
    # ... or when the still model's innovations lose their whiteness: the median
    # over fiducials of their lag-one autocorrelation exceeds this (about 0 ± 0.07
    # when still, whatever the noise; a drift the paper's Q lags pushes it towards
    # 1). Dimensionless, 0 < ρ < 1. Default 0.4.
    lag_level: 0.4
    # Weight of the newest frame in that autocorrelation (EWMA), 0 < w ≤ 1; 0.1
    # averages over about 20 frames. Default 0.1.
    lag_smoothing: 0.1
    # The still model is restarted once the moving model's median fiducial speed
    # stays below this, mm/s, ...  Default 5.0.
    still_speed_mm_s: 5.0
    # ... for this many frames. Default 20.
    still_frames: 20
    # Frames the restarted still model runs before its output is used (then only
    # if its innovations say still, and it holds every fiducial). Default 60.
    settle_frames: 60
    # White-jerk spectral density of the fast model, mm²/s⁵: for motion past the
    # moving model (metres per second, tens of m/s²). null = no fast model.
    # Default 1.0e8.
    fast_q_jerk_mm2_s5: 1.0e8
    # The fast model is the output while the moving model's smoothed, trimmed mean
    # NIS exceeds this (its predictions miss persistently). Dimensionless.
    # Default 12.0.
    fast_enter_nis: 12.0
    # ... until it falls below this; the fast model runs only while that NIS is
    # above it (or it is the output). Dimensionless. Default 4.0.
    fast_exit_nis: 4.0
    # Frames the fast model runs after it starts (from the moving model's
    # estimates) before it may be the output. Default 1.
    fast_warmup_frames: 1
    # A fiducial that is not seen coasts; in the moving and fast models its
    # velocity decays with this time constant, s, ... Default 0.5.
    coast_velocity_s: 0.5
    # ... and its acceleration with this one, s (a constant acceleration carried
    # through a gap runs away: 200 mm in 15 frames at 0.5 m/s). Default 0.05.
    coast_accel_s: 0.05

  gate:
    # Reject single-frame spikes (a cover being placed or removed). null = on for
    # every model except `paper`. Default null.
    enabled: null
    # A measurement whose predicted NIS (χ², 3 dof) exceeds this is rejected for the
    # frame (status `rejected`): by chance 1.4e-6 per test. Default 30.0.
    nis_gate: 30.0
    # Never reject a fiducial more than this many frames in a row: a lasting step is
    # for the occlusion tests. Default 2.
    max_consecutive: 2
    # A fiducial seen again after a gap is not judged by its coasted prediction
    # alone: it restarts at its measurement (with its array's motion), trusted at
    # once where the other fiducials' rigid fit vouches for it, rejected where that
    # fit refutes it; and a fiducial the fit vouches for is not rejected as a spike.
    # false = every fiducial judged by its own prediction. Default true.
    reacquire: true

  occlusion:
    # Occlusion tests, pose and reconstruction, for arrays listed under `arrays`.
    # null = on for every model except `paper`. Default null.
    enabled: null
    # Frames averaged by the geometric (deletion) test. Default 20.
    detect_window: 20
    # Frames averaged when judging that a cover is gone. Default 20.
    clear_window: 20
    # Raise `occluded` when a fiducial's test statistic (χ², 3 dof) stays above this
    # for confirm_frames. Dimensionless. Default 30.0.
    on_level: 30.0
    # Clear it when the statistic stays below this for clear_frames. Default 12.0.
    off_level: 12.0
    # Consecutive frames above on_level before `occluded` is raised. Default 3.
    confirm_frames: 3
    # Consecutive frames below off_level before it is cleared. Default 5.
    clear_frames: 5
    # Consecutive frames above on_level before `occluded` is raised on the step test
    # alone (a shift geometry cannot see, on a still array): a reach that begins with
    # one fiducial looks like its step for up to ~6 frames. Default 8.
    step_confirm_frames: 8
    # When another fiducial's geometric statistic is within this fraction of the
    # largest, geometry cannot tell them apart and the step test decides. Default 0.7.
    tie_ratio: 0.7
    # Frames the fit residual must stay above the array's fre_max_mm before the
    # `geometry` alert. Default 20.
    fre_frames: 20

  fusion:
    # Rigid fusion, for arrays listed under `arrays` where the occlusion tests run:
    # the array's pose is filtered from its trusted fiducials' measurements and each
    # fiducial's published `xyz` is where that pose places it; its own filter's
    # estimate is published beside it (`own`, docs/protocol.md). A covered
    # fiducial, and every fiducial while the fast model is the output, keeps its own
    # estimate. false = every fiducial's own estimate, as before. Default true.
    enabled: true
    # The moving pose model: white jerk on the array's centroid, mm²/s⁵ (the still
    # pose model is `q`'s made rigid). Default 1.5e5.
    moving_q_jerk_mm2_s5: 1.5e5
    # The moving model's rotation noise, in units of its centroid's. Default 0.1.
    rotation_share: 0.1
    # Probability per frame that a still array starts moving. Default 1.0e-4.
    to_moving: 1.0e-4
    # Probability per frame that a moving array stops. Default 1.0e-2.
    to_still: 1.0e-2
    # A frame whose fused positions are farther from a seen fiducial's own estimate
    # than this (Σ d²/σ² over the axes, χ²-like, in the own estimate's σ), and farther
    # from the measurements than the own estimates are, publishes the own estimates
    # and the pose restarts from the filters (motion past the pose's model).
    # Default 12.0.
    consistency_level: 12.0

alerts:
  # Frames a fiducial seen before may be absent before `missing` is raised. Default 2.
  missing_after_frames: 2
  # Absent for more than this many frames: `lost`; its filter is dropped and restarts
  # when the fiducial returns. Default 40 (0.2 s at 200 fps).
  lost_after_frames: 40
  # Seconds without an accepted frame of an array before `stale` (checked by a timer,
  # every fifth of this, at most 20 ms apart). At least 0.01. Default 0.1.
  stale_after_s: 0.1
  # Active alerts are published again this often, with `repeat: true`, so that a UI
  # that missed an edge or joined late converges without asking. Seconds, at least
  # 0.1. Default 1.0.
  repeat_s: 1.0

overload:
  # A filtered frame is published within this many ms of its raw frame's arrival in
  # the service, or not at all: past capacity the oldest frames of an array are shed
  # (the newest wins), counted in kf_frames_shed_total, and the filter predicts
  # across them. Default 20.
  max_age_ms: 20.0
  # `overload` (raised while an array sheds) clears after this many seconds without
  # a shed frame. Default 1.0.
  clear_after_s: 1.0

limits:
  # A raw payload larger than this many bytes is rejected as `malformed` before it
  # is decoded; Zenoh itself drops messages a little larger. Default 65536.
  max_payload_bytes: 65536
  # (tracker, array) streams tracked at once. Default 4096.
  max_streams: 4096
  # With max_streams tracked, a new stream replaces the one silent longest if it has
  # been silent this many seconds (else the new one is rejected). Default 60.
  forget_after_s: 60.0
  # Arrays listed in one state reply; the reply counts the rest. Default 256.
  state_max_arrays: 256
  # State queries answered per second, at most (the rest wait, and a flood overwrites
  # the oldest waiting). Default 20.
  state_replies_per_s: 20.0

zenoh:
  # The keys commented out below are shown with their built-in values. They are left
  # unset on purpose: with a Zenoh file (--zenoh-config deploy/zenoh/service.json5),
  # only keys written here are applied on top of it, and the file speaks for the rest.
  # Uncomment one to force it over any file.
  #
  # `peer` needs no router; `client` goes through the routers in `connect` (and, if
  # the router is not up yet, waits for it, trying every 0.2 s). Default peer.
  # mode: peer
  # Find peers on the LAN by UDP multicast. Naming an endpoint on the command line
  # turns it off for that run. Default true.
  # multicast_scouting: true
  # Zenoh's low-latency unicast transport (no batching, no priority lanes). Every peer
  # of the session must set it alike. Default false; see docs/benchmarks.md.
  # low_latency: false
  # The lease this service announces, ms: the router (or a peer) that hears nothing
  # from it for this long drops its link and its liveliness token, so a hung service
  # looks dead to a UI within about this long. Default 1000.
  # lease_ms: 1000
  # Keep-alive messages sent per lease while there is nothing else to send. Default 4.
  # keep_alive: 4
  #
  # Endpoints to listen on, e.g. ["tcp/0.0.0.0:7447"]; added to a file's. Default [].
  listen: []
  # Endpoints to connect to, e.g. ["tcp/tracker-host:7447"]; added to a file's.
  # Default [].
  connect: []
  # A Zenoh JSON5 configuration for everything else (TLS, routers, access control;
  # deploy/zenoh/service.json5), relative to this file; --zenoh-config overrides it.
  # Default null.
  config_file: null
  # Key prefix: {prefix}/raw/..., {prefix}/filtered/..., {prefix}/alerts/... Default kf.
  prefix: kf

metrics:
  # Prometheus HTTP port (--metrics-port overrides it; 0 = any free port). Default 9464.
  port: 9464
  # Address the metrics endpoint binds to. Default 0.0.0.0.
  bind: 0.0.0.0
  # HTTPS for the metrics, with prometheus-client's own TLS: {certfile, keyfile,
  # client_cafile, client_auth_required}, paths relative to this file; with
  # client_auth_required, only scrapers holding a certificate from client_cafile are
  # served (docs/deploy.md). Default null (plain HTTP).
  tls: null

# Arrays with a known geometry get a pose, occlusion detection and reconstruction of
# missing or covered fiducials. `name` matches the {array} key segment; fiducials are
# {id: [x, y, z]} in mm in the array's own frame; fre_max_mm (default 0.5) is the fit
# residual above which `geometry` is raised. Arrays not listed are filtered fiducial
# by fiducial. Default: none. Example (the paper's simulated array):
#
# arrays:
#   - name: femur
#     fiducials:
#       1: [-157.5, 157.5, 0.0]
#       2: [192.5, -172.5, 0.0]
#       3: [72.5, -152.5, 0.0]
#       4: [92.5, -132.5, 0.0]
#     fre_max_mm: 0.5
arrays: []
