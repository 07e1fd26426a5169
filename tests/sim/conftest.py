import robotap.sim  # noqa: F401  (selects the headless GL backend before mujoco is imported)
