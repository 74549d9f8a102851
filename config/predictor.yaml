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
      # A stamp this much older than the newest emitted one means the clock jumped back.
      backward_jump_ns: 1000000000
      # Largest distance of a segment from its expected length, m (the joint centres of the
      # bundled bag are within 0.05 m of the default 1.75 m body's lengths).
      max_length_deviation_m: 0.15
      # How long an incomplete frame waits for its other joints.
      max_pending_ns: 100000000
      # Plausible shoulder-elbow and elbow-wrist distances, m.
      max_segment_m: 0.8
      # Fastest plausible joint speed between accepted frames, m/s; faster is a teleport. Reaches
      # in the bundled bag peak below 0.7 m/s; 10 m/s is beyond any human arm.
      max_speed_mps: 10.0
      # Plausible shoulder-elbow and elbow-wrist distances, m.
      min_segment_m: 0.05
      # Stamps closer than this are the same frame.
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
    markers:
      # Publish the markers every n-th time the paths go out, >= 1
      every_n: 2
    models:
      # Depth of the latched models subscription, [1, 10000]
      max_persons: 16
    # Person id in converged/1 and prediction/info; '' = the first namespace component, else
    # 'person'
    person_id: ''
    prediction:
      # Std of each coordinate of a ``'fallback'`` output, m.
      fallback_std_m: 0.1
      # Predicted coordinates beyond this are invalid (fallback), m.
      max_abs_position_m: 100.0
      # Most targets rolled out per sample (cost bound; the most likely first).
      max_mixture_targets: 3
      # Horizon once the predicted end has passed (keeps times strictly increasing), s.
      min_horizon_s: 0.05
      # Targets below this posterior are left out of the mixture, in [0, 1).
      min_target_probability: 0.01
      # Worth of the minimum-jerk completion in demonstrations (>= 0, 0 = off): each target's
      # roll-out is mixed with a minimum-jerk completion from the observed state to its
      # conditioned end, weight ``kappa / (kappa + n_demos)``
      # (:meth:`~hybrid_predictor.phase.PhaseEstimator.complete_minimum_jerk`; 1 as chosen
      # offline).
      minimum_jerk_kappa: 1.0
      # Growth of that weight with the estimated phase ``phi`` of the newest sample (>= 0, 0 =
      # constant): ``beta_0 + (1 - beta_0) phi^r`` (2 as chosen offline,
      # ``reach_eval.evaluation.OursConfig``).
      minimum_jerk_rise: 2.0
      # Candidate durations of the phase estimator. Its batched Cholesky (one 90x90 per candidate
      # and target) is most of the per-sample cost; 9 instead of the estimator's 15 cut it by 40
      # % with the same errors on ADL003 R (mean wrist RMSE at 30 % 2.9 / 1.0 cm against 3.0 /
      # 1.0 cm, first / second pass).
      n_phase_candidates: 9
      # Future steps of every output, evenly spaced from just after the newest sample to the
      # predicted end.
      n_steps: 50
      # Tempering of the phase estimator's likelihood (over its candidate durations), in (0, 1].
      # 1 (untempered) as chosen offline on ADL001-ADL004 (``OursConfig. evidence_weight``);
      # measured online (``bench/bench_online_accuracy.py``, 30 %, k >= 2, pooled wrist / elbow
      # DTW, cm; 0.1 -> 0.3 -> 1): bundled bag 0.62 / 0.70 -> 0.62 / 0.65 -> 0.61 / 0.59
      # (baseline 0.76 / 0.56); ADL001, 002, 004, 005 1.15 / 0.92 -> 1.11 / 0.85 -> 1.08 / 0.79
      # (baseline 0.96 / 0.76).
      phase_evidence_weight: 1.0
      # A target's roll-out needs only the MAP candidate duration. Its estimator evaluates every
      # candidate on every N-th sample; in between it climbs to a more probable neighbour, from
      # the prior's mode on the first sample of a movement and from the previous MAP after, 3-5
      # factorisations instead of ``n_phase_candidates``
      # (:meth:`~hybrid_predictor.fast_path.PhaseEstimator.map_conditioned`). 1 = every candidate
      # on every sample. On the bundled bag's ADL003 R stream (at 250 and at 100 Hz) the
      # predictions are those of 1 to the last bit, and the online errors on both bags to the
      # reported digit; the core's median 1.26 -> 1.14 ms.
      phase_map_full_every: 10
      # Points whose coordinates the phase estimator observes (its likelihood, the ``'phase'``
      # target evidence and the conditioning, eq. 11); the others are predicted from the
      # conditioned weights of these (exact Gaussian regression of their weights on the observed
      # ones, :mod:`hybrid_predictor.fast_path`). ``('elbow', 'wrist')`` (default), as the
      # offline evaluation's ``OursConfig.observed_points``: the estimator factorises 60 x 60
      # instead of 90 x 90 posterior precisions, and the shoulder, which moves little, adds
      # mostly marker noise to the evidence. Measured (``bench/bench_online_accuracy.py``, 30 %
      # observed, k >= 2, pooled, cm; elbow and wrist / all three observed): bundled bag wrist
      # DTW 0.63 / 0.67, elbow DTW 0.70 / 0.70, shoulder RMSE 0.67 / 0.51 (holding the shoulder
      # where it is: 3.76); ADL001, 002, 004, 005 wrist DTW 1.40 / 1.56, elbow DTW 0.99 / 1.04,
      # shoulder RMSE 0.98 / 0.73 (held: 3.47). The unobserved shoulder is a little worse, the
      # scored points better. Per-sample cost during movements 1.85 / 2.41 ms median
      # (``bench/bench_pipeline.py --only-base``, fed interleaved in one process).
      phase_observed_points: ['elbow', 'wrist']
      # Return a ``'resting'`` output between movements instead of None.
      publish_resting: false
      # Horizon of a resting output, s.
      resting_horizon_s: 0.5
      # Evidence of the targets. ``'phase'`` (default): each target's prefix likelihood under its
      # ProMP (absolute positions of ``phase_observed_points``), marginalised over the phase
      # estimator's duration grid with the grid's normalised duration prior, tempered by
      # ``target_evidence_weight``; the estimators are the ones the roll-out uses, so every
      # target is estimated on every sample. ``'posterior'``: :class:`TargetPosterior` (start-
      # aligned prefix of ``targets.observed_points`` at the model's mean duration, tempered by
      # ``targets.evidence_weight``).
      target_evidence: 'phase'
      # Candidate durations of the pooled evidence's shared grid (>= 2; the roll-out's estimators
      # keep ``n_phase_candidates``): the evidence sums over them, so a coarse grid serves.
      # Measured with one evidence estimator per target, 5 against 9: the same errors on both
      # bags to the reported digit, p99 of the core 3.34 -> 3.19-3.40 ms (within the run-to-run
      # spread); 3: wrist DTW 0.95 -> 0.94 cm on ADL001, 002, 004, 005, 0.61 -> 0.62 on the
      # bundled bag.
      target_evidence_candidates: 5
      # Covariance of the models whose likelihood is the ``'phase'`` target evidence. ``'own'``:
      # each target's ProMP as learned. ``'pooled'`` (default): each target's mean weights under
      # one covariance, the targets' posterior covariances averaged with their inverse-Wishart
      # degrees of freedom (prior strength + demonstrations) as weights, as linear discriminant
      # analysis pools class covariances. A target learned from one reach has a wide covariance
      # dominated by the prior; with its own covariance it pays that width in the evidence
      # against a target learned from five (a larger Occam factor), and the prefix of its next
      # reach was ascribed to the old target. The roll-out always uses each target's own model.
      # Measured (``bench/bench_online_accuracy.py``, 30 %, k >= 2, pooled over trials, ours /
      # baseline, cm; own -> pooled): ADL001, 002, 004, 005 wrist DTW 1.08 -> 0.95 (0.96), RMSE
      # 1.45 -> 1.32 (1.46), elbow DTW 0.79 -> 0.76 (0.76), P(true target) < 0.5 in 1 -> 0 of 64
      # reaches (ADL001 FL2 0.29 -> 0.60, FR2 0.63 -> 0.80, FR3 0.61 -> 0.83, ADL004 FR2 0.59 ->
      # 0.69); the bundled bag unchanged (wrist DTW 0.61, elbow 0.59). Chosen looking at the
      # ADL001 trials of that bag, so it is no clean hold-out for this choice. Cost: with one
      # covariance for all targets, one factorisation per candidate duration gives every target's
      # evidence (:meth:`~hybrid_predictor.fast_path.PhaseEstimator.log_likelihoods`, the
      # targets' information vectors as extra rows of one bordered Cholesky), on one grid
      # spanning the targets' candidate ranges, each with its own duration prior on it.
      # ``bench/bench_node_latency.py --role core``, 'own' -> one evidence estimator per target
      # -> the shared one: samples with two targets mixed 2.35 -> 3.27 -> 2.8 ms median, p99 of
      # all 2.49 -> 3.34 -> 2.95-3.22 ms (median 1.3 ms throughout); the errors above are the
      # same with both pooled variants. Taking the evidence model's MAP duration for the roll-out
      # instead (one factorisation instead of nine) was cheaper but worse on the bundled bag
      # (elbow DTW 0.59 -> 0.63 cm).
      target_evidence_covariance: 'pooled'
      # Tempering of the ``'phase'`` evidence, in (0, 1]; 1 (default) = the untempered posterior.
      # Measured on all 8 UE-ADL subjects (the bundled bag and a bag of ADL001, 002, 004, 005,
      # 006, 007; ``bench/bench_online_accuracy.py --passes 2``, 128 + 160 reaches with k >= 2 in
      # pass 1 + 2), 0.5 -> 0.75 -> 1: wrist DTW at 30 % 0.814 -> 0.769 -> 0.744 cm in pass 1,
      # 0.538 -> 0.495 -> 0.481 in pass 2; at 30 % the most likely target was wrong in 1 of the
      # 288 reaches with 0.5 (pass 2) and in none with 0.75 or 1, P(true target) 0.986 -> 0.992
      # -> 0.995 in pass 1, log loss 0.016 -> 0.009 -> 0.006. At 10 and 20 % the log loss fell
      # with the weight too (10 %, pass 2: 0.246 -> 0.194 -> 0.165), the Brier score as well
      # except at 20 % in pass 1 (0.028, 0.027, 0.028), with the same wrong counts (10 of 128 at
      # 10 %, pass 1). The tempering was 0.5 before the pooled covariance and the onset window:
      # then 1 was overconfident (P = 0.99 on the wrong target for the second across reach of
      # ADL003 R in pass 2). On the bundled bag alone wrist DTW at 30 % stays 0.61 cm (pass 1).
      target_evidence_weight: 1.0
      # The ``'phase'`` evidence is conditional on the onset posture: each target's prefix log-
      # likelihood minus that of the samples in the first ``target_onset_window_s`` after onset
      # (:func:`onset_log_density`), i.e. log p(rest of the prefix | onset samples, target).
      # Where the arm starts is not evidence of where it goes (tasks recorded in blocks share a
      # start posture with the previous block's target); 0 = absolute evidence. Measured
      # (``bench/bench_online_accuracy.py``, wrist DTW at 30 %, k >= 2, pooled, ours / baseline;
      # 0 -> 0.01 -> 0.05 s): bundled bag 0.63 -> 0.62 -> 0.62 cm (0.76); ADL001, 002, 004, 005
      # 1.40 -> 1.20 -> 1.16 cm (0.96; P(true) < 0.5 in 4 -> 2 -> 1 of 64 reaches).
      target_onset_window_s: 0.05
      # Prior over the targets of the ``'phase'`` evidence at each movement onset. ``'uniform'``
      # (default); ``'counts'``: past movements per target (:meth:`TargetSet.prior`), which
      # favours the target reached most so far: when a person turns to a newly discovered target
      # it starts at 1 : 5 after five reaches to the old one. Measured
      # (``bench/bench_online_accuracy.py``, wrist DTW at 30 %, k >= 2, pooled; 'counts' /
      # 'uniform'): bundled bag 0.77 / 0.67 cm, ADL001, 002, 004, 005 1.65 / 1.56 cm (P(true) <
      # 0.5 in 5 / 4 of 64 reaches).
      target_prior: 'uniform'
      # Samples between two estimates of a pruned target (staggered over the targets).
      target_prune_check_every: 10
      # With the ``'phase'`` evidence, a target whose posterior falls below this (and is not the
      # most likely) is pruned: its probability counts as 0 and its phase estimate (a Cholesky
      # factor per candidate duration, most of a target's per-sample cost) is skipped, except on
      # every ``target_prune_check_every``-th sample, when it is estimated again and comes back
      # if it has risen above the threshold (the evidence is not monotone: a movement that is
      # none of the targets, e.g. settling after a reach, can turn it round). In [0,
      # min_target_probability], 0 = never.
      target_prune_probability: 0.0001
    promp:
      # Samples of the converged mean in a ``ConvergedMovement`` (>= 2).
      converged_n_samples: 100
      # Worth of the prior mean (fallback line or composite seed) in demonstrations
      # (:class:`~hybrid_predictor.promp.ProMP`; handed to the default seeder through
      # ``seeding.seed.promp_options`` unless that sets its own). 0.1 as in the offline
      # evaluation (``OursConfig``): with 1 the ProMP of a target learned from one reach is
      # halfway between that reach and the seed.
      kappa_0: 0.1
      # Consecutive updates below the threshold for convergence.
      kl_n_consecutive: 3
      # KL per weight between successive posteriors below which an update counts as converged,
      # nats (:class:`~hybrid_predictor.promp.ConvergenceMonitor`).
      kl_threshold: 0.01
      # Basis functions per coordinate of the fallback prior (the seed's come from
      # ``seeding.seed``).
      n_basis: 10
      # Observation noise of the fallback prior's ProMP, m.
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
        # ``a``.
        intercept_s: 0.497
        # Clip of the result (observed reach windows: 0.48-2.72 s).
        max_duration_s: 3.0
        # Clip of the result (observed reach windows: 0.48-2.72 s).
        min_duration_s: 0.3
        # ``b``.
        slope_s_per_m: 1.793
      # Request composite-model seeds; False keeps the fallback prior for good.
      enabled: true
      # Shoulder and elbow displacement of the fallback over the wrist displacement (0.23 is the
      # seeder's fitted shoulder lean; the elbow about halfway).
      fallback_elbow_ratio: 0.5
      # Samples of the fallback line handed to ``ProMP.from_seed`` (>= 2).
      fallback_n_samples: 51
      # Prior std of the fallback ProMP around the minimum-jerk line, m (as the seed's, see
      # ``seed``).
      fallback_prior_std_m: 0.03
      # Shoulder and elbow displacement of the fallback over the wrist displacement (0.23 is the
      # seeder's fitted shoulder lean; the elbow about halfway).
      fallback_shoulder_ratio: 0.23
      seed:
        # Blend the observed-minus-model start offset out over the reach.
        anchor_start: true
        # alpha in ``BASIC_COSTS`` order (HJ, JJ, TC, Geo, Enr) without a person model: torque
        # change with a little joint jerk, (0, 0.02, 0.98, 0, 0), as the IOC finds TC-dominated
        # weights on the UE-ADL reaches. Seeding the first trial of every subject, task and arm
        # (32 reaches) with the observed start, end and duration, the seed's wrist is 1.45 cm
        # (mean averaged DTW) from the observation with these weights, 1.54 cm with (0.05, 0.05,
        # 0.8, 0.05, 0.05) and 1.94 cm with ``ioc_worker.person_model.PAPER_START_WEIGHTS`` (the
        # empty GPR's prior mean); a minimum-jerk straight line to the same target is 1.67 cm
        # (``bench/bench_seeding.py``). The three test trials are among the 32.
        default_weights: [0.0, 0.02, 0.98, 0.0, 0.0]
        duration:
          # ``a``.
          intercept_s: 0.497
          # Clip of the result (observed reach windows: 0.48-2.72 s).
          max_duration_s: 3.0
          # Clip of the result (observed reach windows: 0.48-2.72 s).
          min_duration_s: 0.3
          # ``b``.
          slope_s_per_m: 1.793
        # Where the elbow sits on its circle about the shoulder-wrist axis (the swivel angle: the
        # degree of freedom the 3-DoF model lacks, its arm plane contains the forward axis; see
        # the module docstring). ``'least_motion'``: at every instant the model's elbow is turned
        # about that axis to the point of its circle nearest to the observed start elbow (the
        # least elbow displacement); ``'model'``: the model's own elbow. First trials of the 32
        # UE-ADL sequences (``bench/bench_seeding.py``): elbow averaged DTW 5.3 -> 2.3 cm mean,
        # final elbow 6.1 -> 3.1 cm off; the wrist is the same.
        elbow_swivel: 'least_motion'
        # ProMP basis functions per coordinate.
        n_basis: 10
        # Samples of the seed trajectory, evenly spaced from 0 to T.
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
          # qd limit rad s
          qd_limit_rad_s: inf
          # qdd limit rad s2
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
        # What to do with a target beyond the limit.
        out_of_reach: 'lean'
        # Prior std of the ProMP around the seed, m. 0.03 m: about the spread of repetitions plus
        # the seed's error; the prefix evidence that compares targets needs priors of that width
        # (``docs/tuning/prediction.md``).
        prior_std_m: 0.03
        # Largest wrist-shoulder distance of the target posture over the arm's reach.
        reach_limit_ratio: 0.98
        # Shoulder displacement over the wrist displacement (see the module docstring).
        shoulder_lean_ratio: 0.23
        # Seed of the weight samples.
        spread_random_state: 0
        # 0 (default): the prior std is ``prior_std_m``. n > 0 with a person model: n weight
        # vectors are drawn from the GPR's predictive distribution at (q_s, q_e), each one's OCP
        # is solved (warm started, same S) and drawn like the seed; the RMS deviation of these
        # trajectories from the seed (``Seed.weight_spread_m``) is added in quadrature:
        # ``sqrt(prior_std_m^2 + spread^2)``: what the model lacks plus what the weights leave
        # open. Costs n warm OCP solves (about 25 ms each). Measured: 0.1 mm RMS for 10 samples
        # of a 4-point GPR on a 0.9 s forward reach (TC-dominated mixtures draw nearly the same
        # path; even TC against the paper's start weights differs by 2 mm RMS), negligible next
        # to what the model lacks, hence off by default.
        spread_samples: 0
        # The target is known: the ProMP prior is tightened at the wrist's end to this std around
        # the target (``ProMP(end_std_m=..., end_dims=wrist)``), m. 0.01: about the scatter of
        # the final wrist position between repetitions of a UE-ADL task (1.0 cm mean distance
        # from the earlier repetitions' mean end); a prior 3-10 cm wide there lets the
        # conditioning on the prefix drag the predicted end away from a target that is known.
        # None: the end is as uncertain as the rest of the seed.
        target_std_m: 0.01
        # Scale factors S of eq. 6 for the task (five single-cost OCPs, balancing form, as the
        # IOC uses them); False takes S = 1 (faster, but alpha then means something else than in
        # the IOC).
        task_scales: true
      # Seed and fallback durations = mean of the target's previous movements, if any.
      use_previous_durations: true
    segmentation:
      # History kept for backdating the onset, s.
      backdate_max_s: 1.0
      # Lower level the onset is backdated to (<= ``onset_speed_mps``), m/s.
      backdate_speed_mps: 0.05
      # Rest time after the last moving run that ends a movement: the pause tolerance, s.
      end_dwell_s: 0.3
      # Below this speed the hand counts as resting (<= ``onset_speed_mps``), m/s.
      end_speed_mps: 0.05
      # Samples of the causal least-squares slope (>= 3); 9 = 80 ms at 100 Hz.
      filter_window: 9
      # Accepted movement durations (onset to end), s.
      max_duration_s: 4.0
      # Largest accepted interval between valid samples; longer resets, s.
      max_gap_s: 0.1
      # Minimal wrist distance between start and end posture, m.
      min_displacement_m: 0.05
      # Accepted movement durations (onset to end), s.
      min_duration_s: 0.3
      # How long the speed must stay above ``onset_speed_mps``, s.
      onset_min_duration_s: 0.05
      # Speed that must be exceeded for ``onset_min_duration_s`` to detect an onset, m/s.
      onset_speed_mps: 0.1
      # Minimal length of a run above ``end_speed_mps`` to count as motion inside a movement
      # (shorter blips are ignored), s.
      resume_min_duration_s: 0.1
      # Time constant of an extra exponential smoother on the speed, s; 0 = off.
      speed_smoothing_tau_s: 0.0
    # Tracked arm; '' = L for a namespace ending in left, else R, one of '', 'R', 'L'
    side: ''
    # If enabled, start the ~/get_type_description service.
    start_type_description_service: true
    targets:
      # Translate the prefix onto the model's mean start before scoring.
      align_start: true
      # Assignment / clustering radius around a target, m.
      cluster_radius_m: 0.08
      # Phase scale for a model without ``duration_mean_s_``, s.
      default_duration_s: 1.0
      # Noise of the wrist displacement in the geometric fallback, m.
      direction_noise_m: 0.01
      # Found new targets from end points away from every target.
      discover: true
      # Tempering of the models' log-likelihood, in (0, 1].
      evidence_weight: 0.1
      # Points stacked (in this order) into a model's observation vector.
      observed_points: ['elbow', 'wrist']
      # Scale of the penalty for progress beyond a target, m.
      overshoot_sd_m: 0.05
      # Spread of the displacement direction around the target direction, rad.
      path_angle_sd_rad: 0.35
      # Published policy, ``'mixture'`` or ``'most_likely'``.
      policy: 'mixture'
      # Known targets as x1, y1, z1, x2, ... in the world frame; [0.0] = none (discovered by
      # clustering end points), m
      positions_m: [0.0]
      # Dirichlet pseudo-count added to every target's count for the prior (> 0).
      prior_pseudo_count: 1.0
