# tagslam default preset. Every key is optional; the values here are the defaults.
# Units: m, rad, px. Pose covariances and sigmas in GTSAM's [rot; trans] order.
detector:
  family: auto              # auto = the sequence's tag family
  engine: auto              # auto | opencv | apriltag3 | eth (auto: eth for 2-bit tag36h11, a Kalibr AprilGrid; else opencv)
  marker_border_bits: 1
  corner_refinement: edges  # edges | subpix | apriltag | contour | none (edges: line fit on each side; apriltag3: edges | none)
  refinement_window: 5      # refinement_*: OpenCV's subpix / contour / apriltag
  refinement_max_iterations: 30
  refinement_min_accuracy: 0.01
  quad_decimate: 1.0        # apriltag3, eth: tags searched on an image this many times smaller (2: ~3-5x faster, misses small tags)
  quad_sigma: 0.0           # apriltag3: blur (px) before the quad search; negative sharpens
  refine_edges: true        # apriltag3: its own edge refinement of the quads
  decode_sharpening: 0.25   # apriltag3
  workers: 2
  cache: true
observation:
  pixel_sigma: 0.5          # corner noise (px) carried into pose space by the reprojection Jacobian
  min_sigma_rot: 1.0e-4
  min_sigma_trans: 1.0e-4
  max_reprojection_error_px: 4.0
  min_tag_area_px: 100.0
  min_view_angle_deg: 0.0   # line of sight closer than this to the tag's plane: rejected (steep_view); 0 = off
  ambiguity_ratio: 1.0      # best/other IPPE reprojection error at or above this: flagged ambiguous, never places a frame alone (1: none)
odometry:
  use: true
  at_rest: false            # true: TagSLAM's fake odometry (zero steps), no robot: single-frame tags join at the end
  adaptive: false           # true: TagSLAM's adaptive noise (deviation from constant velocity), clamped below
  acceleration_min: 5.0     # m/s^2: the adaptive translation sigma is at least this x dt^2
  acceleration_max: 50.0    # m/s^2: and at most this x dt^2
  angular_acceleration_min: 5.0   # rad/s^2, likewise for the rotation sigma
  angular_acceleration_max: 50.0
  alpha1: 0.008             # rot from rot   (AMCL odom_alpha1, as variances per rad^2 / m^2)
  alpha2: 0.012             # rot from trans
  alpha3: 0.012             # trans from trans
  alpha4: 0.008             # trans from rot
  min_sigma_rot: 1.0e-3
  min_sigma_trans: 2.0e-3
  planar: true
  planar_sigma_z: 0.01
  planar_sigma_roll_pitch: 0.01
anchor:
  tag_id: null              # null: the first tag seen is the origin (the paper's choice)
  position: [0.0, 0.0, 0.0]
  orientation: [0.0, 0.0, 0.0, 1.0]
  sigma_rot: 1.0e-6
  sigma_trans: 1.0e-6
tags:
  size: null                # m; null = the sequence's default tag size
  sizes: {}                 # per id, e.g. {7: 0.2}
  ignore: []                # ids whose detections are dropped
  known: []                 # pose priors, e.g. [{id: 0, position: [0, 0, 0], orientation: [0, 0, 0, 1],
                            #   sigma_rot: 0.001, sigma_trans: 0.001}]; they fix the map frame
input:                      # recordings: bags, TagSLAM setups, image folders, videos
  tag_topics: []            # recorded detections; [] = every tag-detection topic
  image_topics: []          # images to detect, when there is no tag topic; [] = every image topic
  odometry_topic: null      # null = the bag's only odometry topic; "" = none
  baseline_topics: null     # pose tracks to evaluate beside tagslam (e.g. [/amcl_pose]); null = all
  robot_frame: base_link    # frame of /tf_static camera extrinsics and of the odometry's robot
  sync_tolerance_s: 0.0     # cameras' messages this close are one frame; 0 = exact stamps
  corner_order: auto        # of recorded detections: auto (by message type) | opencv | apriltag | apriltag3
  frame_rate: null          # Hz, image folders and videos without stamps
  allow_unsupported: false  # TagSLAM setups: run without the settings tagslam does not implement (false: stop, naming them)
  tagslam_odometry_pairing: false  # TagSLAM setups: odometry paired with the frames as TagSLAM's sync pairs it (true) or interpolated at their stamps
  tagslam_sync: false       # TagSLAM setups: only the frames with a message of every tag topic, as TagSLAM's synchroniser (true), or every frame
backend:
  name: isam2               # isam2 | chain | batch | odometry
  robust_kernel: huber      # none | huber | cauchy | tukey | geman_mcclure
  robust_param: 1.345
  relinearize_threshold: 0.01
  relinearize_skip: 1
  factorization: cholesky   # cholesky | qr (iSAM2's; falls back to QR if Cholesky fails)
  batch_max_iterations: 100
  covariances: true
  revisit_unplaced: true    # frames seen before their tags joined the map are placed once they do
  odometry_kernel: none     # robust kernel of odometry factors (none | huber | cauchy | tukey | geman_mcclure)
  odometry_kernel_param: 1.345
  prior_kernel: none        # ... of tag priors (anchor, tags.known)
  prior_kernel_param: 1.345
  gate_chi2: 27.86          # chi-square (6 dof, p 0.9999) gate of each observation against the frame's consensus; 0 = off
  gate_min_sigma_rot: 2.0e-3    # rad, floor of a map tag's uncertainty in the gate
  gate_min_sigma_trans: 5.0e-3  # m
  gate_max_slip_m: 0.5      # one tag against odometry: a disagreement up to this is an odometry slip (the tag wins)
  gate_max_slip_deg: 30.0
  gate_mutual: false        # true: an observation joins a frame's agreeing set only if it agrees with every other observation of it
  new_tag_sightings: 2      # a new tag joins the map once this many sightings from different frames agree
  marginal_refresh_frames: 50   # isam2: a tag's marginal covariance in the gate is recomputed this often
  polish: true              # isam2: re-solve the whole graph with LM from its estimate at the end
  polish_max_factors: 30000 # skip the polish on larger graphs (its cost grows with the graph)
  ambiguity_continuity_s: 1.0  # an ambiguous tag alone in view: the solution nearest the pose this recent
  factor_model: corners     # corners | pose (corners: isam2/batch re-solve at the end with each detection's 4 corner residuals, as TagSLAM)
  corners_max_iterations: 50        # corners: Levenberg-Marquardt iterations at most
  corners_relative_tolerance: 1.0e-5  # corners: stop when the cost falls by less than this fraction (GTSAM's LM default)
  corners_small_tags: false  # corners: detections below observation.min_tag_area_px join the refinement (TagSLAM's minimum_tag_area)
  corners_steep_views: false # corners: detections below observation.min_view_angle_deg join the final solve (TagSLAM's minimum_viewing_angle)
localize:                   # tagslam localize: robot poses against a saved map
  lag_s: 2.0                # fixed-lag smoother window (s); older poses are marginalised
  map_uncertainty: prior    # prior: map tags' stored covariances count | fixed: tags exact
  add_new_tags: false       # place tags not in the map (written to tags.yaml, not used to localize)
  covariances: true         # keep each pose's marginal covariance (NEES with ground truth)
