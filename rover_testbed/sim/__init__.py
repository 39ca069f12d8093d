"""The MuJoCo simulation: the rover model, its controller, the sensors and the physics loop."""


def mujoco_version() -> str:
    """The MuJoCo release the physics runs on. The same seeds give other trajectories on
    another release (its numerics change between them: on the paper's circle MuJoCo 3.17 and
    4.2 drive apart by up to 1.7 cm), so Runs, Table 2 and stress plans record it."""
    import mujoco

    return mujoco.__version__
