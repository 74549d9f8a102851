# reach_ioc_worker: every parameter with its default and its meaning.
# Generated from the node's declarations; test/test_config_files.py keeps it in step:
#   .venv/bin/python -m reach_ros.parameter_file ioc_worker > config/ioc_worker.yaml
# All parameters are read once at start (read-only). The /**/ key applies under any
# namespace, e.g. reach_ioc_worker --ros-args -r __ns:=/adl003/right \
#   --params-file config/ioc_worker.yaml
/**/ioc_worker:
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
      # Arm of a converged/1 movement (converged/2 names its own; a left arm is mirrored), one of
      # 'R', 'L'
      side: 'R'
      # Measured shoulder-elbow length; 0 = from the height, m, [0, 1]
      upper_arm_m: 0.0
    # main() configures and activates the node at start
    autostart: true
    # Period of /diagnostics, s, [0.1, 60]
    diagnostics_period_s: 1.0
    ioc:
      # Compile the OCP to C (cached on disk)
      codegen: true
      # Lower-level OCP solves per run, [10, 10000]
      max_ocp_per_run: 150
      # OCP shooting intervals, [5, 400]
      n_intervals: 50
      # Initial trust-region radii, one upper-level run each, > 0
      radii: [0.15, 0.3, 0.45]
    # Persons with a model; also the depth of the latched models topic, [1, 10000]
    max_persons: 64
    # Person model store: <person>.json, pending/, failed/, ledger/
    model_dir: '~/.local/share/human_reach_prediction/person_models'
    # Period of publishing updated models, s, [0.01, 10]
    poll_period_s: 0.2
    # Population GPR JSON (person_model/2 or WeightGpr data); '' = the paper's IOC start weights
    population_model_path: ''
    # If enabled, start the ~/get_type_description service.
    start_type_description_service: true
    # Niceness added to the IOC worker processes, [0, 19]
    worker_nice: 10
    # IOC worker processes (one IOC each), [1, 64]
    workers: 1
