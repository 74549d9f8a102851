"""IOC worker node parameters shared by the node tests: a small, fast IOC and a fixed arm."""


def ioc_worker_overrides(model_dir, population_model_path=None):
    """Return the parameter overrides of an in-process IOC worker node storing in model_dir."""
    from rclpy.parameter import Parameter
    population = ([] if population_model_path is None
                  else [Parameter('population_model_path', value=str(population_model_path))])
    return [Parameter('model_dir', value=str(model_dir)), *population,
            Parameter('max_persons', value=4),
            Parameter('ioc.n_intervals', value=20),
            Parameter('ioc.radii', Parameter.Type.DOUBLE_ARRAY, [0.3]),
            Parameter('poll_period_s', value=0.05),
            Parameter('diagnostics_period_s', value=0.2),
            Parameter('arm.height_m', value=1.8), Parameter('arm.mass_kg', value=100.0),
            Parameter('arm.upper_arm_m', value=0.3108),
            Parameter('arm.forearm_m', value=0.2903)]
