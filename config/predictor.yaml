# reach_predictor: every parameter with its default and its meaning.
# Generated from the node's declarations; test/test_config_files.py keeps it in step:
#   .venv/bin/python -m reach_ros.parameter_file predictor > config/predictor.yaml
# All parameters are read once at start (read-only). The /**/ key applies under any
# namespace, e.g. reach_predictor --ros-args -r __ns:=/adl003/right \
#   --params-file config/predictor.yaml
/**/reach_predictor:
  ros__parameters:
    arm:
      # Measured elbow-wrist length; 0 = from the height, m, [0, 1]
      forearm_m: 0.0
      # Body height, m, [1, 2.5]
      height_m: 1.75
      # Body mass, kg, [20, 250]
      mass_kg: 75.0
      # Anthropometric table, one of 'M', 'F'
      sex: 'M'
      # Measured shoulder-elbow length; 0 = from the height, m, [0, 1]
      upper_arm_m: 0.0
    assembly:
      # A stamp this much older than the newest emitted one means the clock jumped back, ns, >= 0
      backward_jump_ns: 1000000000
      # A stamp this much newer than the newest emitted one means the clock jumped ahead, ns, >=
      # 0
      forward_jump_ns: 5000000000
      # Complete frames of a jumped clock, in a row, that adopt it (fewer: its stamps are
      # dropped), [1, 1000]
      jump_confirm_frames: 3
      # Longest gap between two samples of a separately stamped joint that is interpolated to the
      # wrist's stamp; 0 = stamps must match, ns, >= 0
      max_interpolation_gap_ns: 50000000
      # Largest distance of a segment from its expected length, m, > 0
      max_length_deviation_m: 0.15
      # How long an incomplete frame waits for its other joints, ns, >= 0
      max_pending_ns: 100000000
      # Longest plausible shoulder-elbow and elbow-wrist distance, m, > 0
      max_segment_m: 0.8
      # Fastest plausible joint speed between accepted frames; faster is a teleport, m/s, > 0
      max_speed_mps: 10.0
      # Shortest plausible shoulder-elbow and elbow-wrist distance, m, > 0
      min_segment_m: 0.05
      # Stamps closer than this are the same frame, ns, >= 0
      tolerance_ns: 500000
    coalesce:
      # Waiting pose messages taken before predicting once, on the newest; 0 = predict on every
      # sample, >= 0
      max_messages: 300
    diagnostics:
      # Period of /diagnostics, s, > 0
      period_s: 1.0
    # Executor: rclpy.experimental.EventsExecutor or the SingleThreadedExecutor, one of 'events',
    # 'single'
    executor: 'events'
    # World frame of the poses and the outputs
    frame_id: 'world'
    input:
      # Pose of tracker_frame in the world: x, y, z (m), qx, qy, qz, qw; a /tf_static transform
      # replaces it
      frame_to_world: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
      # Shoulder x, y, z (world frame) of a JointState without shoulder_x/y/z; [0.0] = the
      # message must hold it, m
      shoulder_position_m: [0.0]
      # Name of each pose of a skeleton PoseArray, in order; the poses named shoulder, elbow and
      # wrist are used
      skeleton_joints: ['shoulder', 'elbow', 'wrist']
      # Arm input: poses (shoulder/elbow/wrist PoseStamped), skeleton (PoseArray), joint_states
      # (JointState of q1..q3 and the shoulder) or tf (/tf, /tf_static; needs tf2_msgs), one of
      # 'poses', 'skeleton', 'joint_states', 'tf'
      source: 'poses'
      # TF child frames of the shoulder, elbow and wrist
      tf_frames: ['shoulder', 'elbow', 'wrist']
      # A second input frame, mapped to the world by frame_to_world; '' = the world frame only
      tracker_frame: ''
    markers:
      # Publish the markers every n-th time the paths go out, >= 1
      every_n: 2
    models:
      # Depth of the latched models subscription, [1, 10000]
      max_persons: 16
    occupancy:
      # Publish prediction/occupancy (computed on its own thread)
      enabled: true
      # Voxel-draw tests per cloud at most; a wide distribution gets fewer draws, >= 10000
      max_evaluations: 4000000
      # Least wall-clock time between two occupancy clouds, s, >= 0
      min_period_s: 0.2
      # Quasi-Monte Carlo draws per step, [16, 65536]
      n_samples: 2048
      # Radius of the upper-arm and forearm capsules, m, (0, 0.5]
      radius_m: 0.06
      # Use every n-th predicted step (and the last), >= 1
      step_stride: 2
      # Niceness added to the occupancy thread, [0, 19]
      thread_nice: 10
      # Least occupancy probability of a published voxel, (0, 1]
      threshold: 0.05
      # Voxel edge, m, [0.005, 0.5]
      voxel_m: 0.04
    open_set:
      # Dirichlet-process concentration alpha: P(new) prior = alpha / (n + alpha) after n
      # reaches, > 0
      concentration: 1.0
      # Relative std of the duration around the duration model's, > 0
      duration_spread: 0.4
      # Elbow over wrist displacement, [0, 1]
      elbow_ratio: 0.5
      # Add a new-target component to every prediction and weigh the targets by their end-point
      # evidence
      enabled: true
      # Scatter of b between people: the direction scatter added while b is not yet learned, rad,
      # >= 0
      lift_between_rad: 0.42
      # Decay of offset and scatter with the travelled fraction, >= 0
      lift_decay: 2.2
      # Prior b of the early direction offset u(0) - u_end, world frame
      lift_prior: [0.0, 0.0, 0.6]
      # Least theta of the angular scatter of u(0) around u_end + b, b the person's own, rad, > 0
      lift_scatter_prior_rad: 0.3
      # Candidate durations of the new-target component, >= 2
      n_durations: 9
      # Prior angular scatter of a reach around its target's mean path at the same distance, at
      # the start (then the person's own), rad, > 0
      path_scatter_rad: 0.15
      # Reach length before the person has one, m, > 0
      population_length_m: 0.3
      # Scatter of reach lengths before the person has two, m, > 0
      population_length_std_m: 0.1
      # Position noise of the new-target prediction, m, > 0
      position_noise_m: 0.002
      # RMS misfit of a minimum-jerk profile to the travel of a real reach, m, > 0
      profile_misfit_m: 0.02
      # Shoulder over wrist displacement, [0, 1]
      shoulder_ratio: 0.23
      # Prior of a target's end scatter per axis, worth one reach, m, > 0
      target_std_m: 0.03
    # Person id in converged/2 and prediction/info; '' = the first namespace component, else
    # 'person'
    person_id: ''
    planner:
      # Publish prediction/trajectory and prediction/joint_trajectory with the paths
      trajectories: true
    prediction:
      # Std of each coordinate of a 'fallback' output, m, > 0
      fallback_std_m: 0.1
      # Predicted coordinates beyond this make the output a fallback, m, > 0
      max_abs_position_m: 100.0
      # Most targets rolled out per sample, the most likely first, >= 1
      max_mixture_targets: 3
      # Horizon once the predicted end has passed, s, > 0
      min_horizon_s: 0.05
      # Targets below this posterior are left out of the mixture, [0, 1)
      min_target_probability: 0.01
      # Worth kappa of the minimum-jerk completion in demonstrations (0: off), >= 0
      minimum_jerk_kappa: 1.0
      # Exponent r of the growth of the completion weight with the phase (0: constant), >= 0
      minimum_jerk_rise: 2.0
      # Candidate durations of the phase estimator, >= 2
      n_phase_candidates: 9
      # Future steps of every output, up to the predicted end, >= 1
      n_steps: 50
      # Tempering of the phase estimator's likelihood (1: untempered), (0, 1]
      phase_evidence_weight: 1.0
      # Samples between evaluations of all candidate durations (in between: MAP hill climb), >= 1
      phase_map_full_every: 10
      # Points the phase estimator observes (eq. 11); the others are regressed on them, one of
      # 'shoulder', 'elbow', 'wrist'
      phase_observed_points: ['elbow', 'wrist']
      # Return a 'resting' output between movements instead of None
      publish_resting: false
      # Horizon of a resting output, s, > 0
      resting_horizon_s: 0.5
      # Target evidence: prefix likelihood over the phase estimator's durations, or
      # TargetPosterior, one of 'phase', 'posterior'
      target_evidence: 'phase'
      # Candidate durations of the pooled evidence's shared grid, >= 2
      target_evidence_candidates: 5
      # Covariance of the 'phase' evidence models: one for all targets or each target's own, one
      # of 'pooled', 'own'
      target_evidence_covariance: 'pooled'
      # Tempering of the 'phase' evidence (1: untempered), (0, 1]
      target_evidence_weight: 1.0
      # Time after onset whose samples the 'phase' evidence is conditioned on (0: none), s, >= 0
      target_onset_window_s: 0.05
      # Prior over the targets at each onset: uniform or past movements per target, one of
      # 'uniform', 'counts'
      target_prior: 'uniform'
      # Samples between two estimates of a pruned target, >= 1
      target_prune_check_every: 10
      # Posterior below which a less likely target is pruned (0: never; <=
      # min_target_probability), >= 0
      target_prune_probability: 0.0001
    promp:
      # Samples of the converged mean sent to the IOC worker, >= 2
      converged_n_samples: 100
      # Worth of the prior mean (fallback line or seed) in demonstrations, > 0
      kappa_0: 0.1
      # Consecutive updates below kl_threshold for convergence, >= 1
      kl_n_consecutive: 3
      # KL per weight between successive posteriors that counts as converged, nat, > 0
      kl_threshold: 0.01
      # Basis functions per coordinate of the fallback ProMP, >= 2
      n_basis: 10
      # Observation noise std of the fallback prior's ProMP, m, > 0
      noise_std_m: 0.005
    realtime:
      # SCHED_FIFO priority of the node's threads, set by main() (needs CAP_SYS_NICE); 0 = normal
      # scheduling, [0, 99]
      priority: 0
    secondary:
      # Least wall-clock time between two publications of the paths and markers; 0 = with every
      # prediction, s, >= 0
      min_period_s: 0.02
    # Where target seeds run: a spawned worker process or the core's thread, one of 'process',
    # 'thread'
    seed_executor: 'process'
    # Niceness added to the seed worker process, [0, 19]
    seed_worker_nice: 10
    seeding:
      duration:
        # Duration a of a reach over no distance, s
        intercept_s: 0.497
        # Longest predicted duration, s, > 0
        max_duration_s: 3.0
        # Shortest predicted duration, s, > 0
        min_duration_s: 0.3
        # Duration b per metre of wrist travel, s/m
        slope_s_per_m: 1.793
      # Request composite-model seeds; false keeps the fallback prior for good
      enabled: true
      # Elbow over wrist displacement of the fallback, [0, 1]
      fallback_elbow_ratio: 0.5
      # Samples of the fallback line handed to ProMP.from_seed, >= 2
      fallback_n_samples: 51
      # Prior std of the fallback ProMP around its line, m, > 0
      fallback_prior_std_m: 0.03
      # Shoulder over wrist displacement of the fallback, [0, 1]
      fallback_shoulder_ratio: 0.23
      seed:
        # Blend the observed-minus-model start offset out over the reach
        anchor_start: true
        # alpha (HJ, JJ, TC, Geo, Enr) without a person model, >= 0
        default_weights: [0.0, 0.02, 0.98, 0.0, 0.0]
        duration:
          # Duration a of a reach over no distance, s
          intercept_s: 0.497
          # Longest predicted duration, s, > 0
          max_duration_s: 3.0
          # Shortest predicted duration, s, > 0
          min_duration_s: 0.3
          # Duration b per metre of wrist travel, s/m
          slope_s_per_m: 1.793
        # Elbow on its circle about the shoulder-wrist axis: nearest the observed start elbow or
        # the model's, one of 'least_motion', 'model'
        elbow_swivel: 'least_motion'
        # ProMP basis functions per coordinate, >= 2
        n_basis: 10
        # Samples of the seed trajectory, evenly spaced from 0 to T, >= 2
        n_samples: 101
        ocp:
          # Compile the NLP functions to C once and load the library (several times faster
          # solves)
          codegen: true
          # C compiler command
          compiler: 'gcc'
          # C compiler optimisation flags
          compiler_flags: ['-O1']
          # IPOPT iteration limit, >= 1
          max_iter: 500
          # Shooting intervals N of equal length T / N, >= 2
          n_intervals: 50
          # Gauss-Legendre points per interval for the cost integrals, >= 1
          n_quadrature: 2
          # Bound on every joint velocity (inf: none), rad/s, > 0
          qd_limit_rad_s: inf
          # Bound on every joint acceleration (inf: none), rad/s^2, > 0
          qdd_limit_rad_s2: inf
          # Relative weight of the joint-jerk regulariser of degenerate single-cost problems, >=
          # 0
          single_cost_regularization: 0.0001
          smoothing:
            # Smoothing of |P| in the energy cost, W, > 0
            energy_eps_w: 0.001
            # Smoothing of sqrt(K2) in the geodesic cost, sqrt(J), > 0
            geodesic_eps: 0.001
          # IPOPT tol and constr_viol_tol, > 0
          tol: 1e-08
          # Initial barrier parameter of warm-started solves, > 0
          warm_mu_init: 1e-06
        # What to do with a target beyond reach_limit_ratio, one of 'lean', 'clamp', 'raise'
        out_of_reach: 'lean'
        # Prior std of the ProMP around the seed, m, > 0
        prior_std_m: 0.03
        # Largest wrist-shoulder distance of the target posture over the arm's reach, (0, 1]
        reach_limit_ratio: 0.98
        # Shoulder over wrist displacement of the seed (0: fixed shoulder), [0, 1)
        shoulder_lean_ratio: 0.23
        # Seed of the weight samples
        spread_random_state: 0
        # GPR weight samples whose OCP spread widens the prior (0: prior_std_m alone), >= 0
        spread_samples: 0
        # Prior std of the wrist's end at the known target (None: unconstrained), m, > 0
        target_std_m: 0.01
        # Scale factors S of eq. 6 for the task (five single-cost OCPs); false: S = 1, faster
        task_scales: true
      # Seed and fallback durations = mean of the target's previous movements, if any
      use_previous_durations: true
    segmentation:
      # History kept for backdating the onset, s, > 0
      backdate_max_s: 1.0
      # Lower level the onset is backdated to (<= onset_speed_mps), m/s, > 0
      backdate_speed_mps: 0.05
      # Rest after the last moving run that ends a movement: the pause tolerance, s, > 0
      end_dwell_s: 0.3
      # Speed below which the hand counts as resting (<= onset_speed_mps), m/s, > 0
      end_speed_mps: 0.05
      # Samples of the causal least-squares slope of the wrist, >= 3
      filter_window: 9
      # Longest accepted movement, onset to end, s, > 0
      max_duration_s: 4.0
      # Longest interval between valid samples; a longer one resets, s, > 0
      max_gap_s: 0.1
      # Shortest wrist distance between start and end posture, m, > 0
      min_displacement_m: 0.05
      # Shortest accepted movement, onset to end, s, > 0
      min_duration_s: 0.3
      # How long the speed must stay above the onset level, s, > 0
      onset_min_duration_s: 0.01
      # Lowest speed to exceed for onset_min_duration_s to detect an onset, m/s, > 0
      onset_speed_mps: 0.05
      # Onset level over the median resting speed (0: onset_speed_mps only), >= 0
      rest_noise_factor: 4.0
      # Highest onset level the rest noise may set, m/s, > 0
      rest_noise_max_mps: 0.1
      # Rest needed to know the rest noise (until then the level is rest_noise_max_mps), s, >= 0
      rest_noise_min_s: 0.1
      # Rest history of the resting-speed median, s, > 0
      rest_noise_window_s: 0.5
      # Shortest run above end_speed_mps that counts as motion inside a movement, s, > 0
      resume_min_duration_s: 0.1
      # Time constant of an extra exponential smoother on the speed (0: off), s, >= 0
      speed_smoothing_tau_s: 0.0
    # Tracked arm; '' = L for a namespace ending in left, else R, one of '', 'R', 'L'
    side: ''
    # If enabled, start the ~/get_type_description service.
    start_type_description_service: true
    targets:
      # Translate the prefix onto the model's mean start before scoring
      align_start: true
      # Assignment and clustering radius around a target, m, > 0
      cluster_radius_m: 0.08
      # Phase scale of a model without duration_mean_s_, s, > 0
      default_duration_s: 1.0
      # Noise of the wrist displacement in the geometric score, m, > 0
      direction_noise_m: 0.01
      # Found new targets from end points away from every target
      discover: true
      # Tempering of the models' log-likelihood, (0, 1]
      evidence_weight: 0.1
      # Points stacked, in this order, into a model's observation vector, one of 'shoulder',
      # 'elbow', 'wrist'
      observed_points: ['elbow', 'wrist']
      # Scale of the penalty for progress beyond a target, m, > 0
      overshoot_sd_m: 0.05
      # Spread of the displacement direction around the target direction, rad, > 0
      path_angle_sd_rad: 0.35
      # Published policy: moment-matched mixture or the most likely target, one of 'mixture',
      # 'most_likely'
      policy: 'mixture'
      # Known targets as x1, y1, z1, x2, ... in the world frame; [0.0] = none (discovered by
      # clustering end points), m
      positions_m: [0.0]
      # Dirichlet pseudo-count added to every target's count for the prior, > 0
      prior_pseudo_count: 1.0
