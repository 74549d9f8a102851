# IOC worker node (reach_ioc_worker). The /**/ key applies under any namespace.
/**/ioc_worker:
  ros__parameters:
    # Folder of the person models (<person>.json, person_model/1) and pending jobs.
    model_dir: ~/.local/share/human_reach_prediction/person_models
    # Depth of the latched models topic: at least the number of persons.
    max_persons: 64
    # Worker processes running IOC jobs.
    workers: 1
    # Niceness added to the worker processes (0-19; 0 = same priority as this node): an IOC
    # runs for seconds to minutes and must not take a core from the predictor beside it.
    worker_nice: 10
    # Optional population model (person_model/1 file or WeightGpr JSON); '' = prior only.
    population_model_path: ''
    # Configure and activate at start.
    autostart: true
    # How often finished jobs are collected and published, s.
    poll_period_s: 0.2
    # Period of /diagnostics, s: queue_length, last_ioc_wall_time_s (duration of the last
    # IOC), last_ioc_finished_wall_s (Unix time), last_ioc_age_s, last_dtw_m (eq. 8),
    # last_averaged_dtw_m, job counts, model_version.<person>, dropped.<reason>.
    diagnostics_period_s: 1.0
    # Arm model of the persons (0.0 lengths = from the height).
    arm: {side: R, height_m: 1.75, mass_kg: 75.0, sex: M, upper_arm_m: 0.0, forearm_m: 0.0}
    # IOC settings: OCP intervals, compiled C code, trust-region radii, budget per run.
    ioc: {n_intervals: 50, codegen: true, radii: [0.15, 0.3, 0.45], max_ocp_per_run: 150}
