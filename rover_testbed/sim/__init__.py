"""The MuJoCo simulation: the rover model, its controller, the sensors and the physics loop."""


def mujoco_version() -> str:
    """The MuJoCo release the physics runs on. The same seeds give other trajectories on
    another release (its contact solver changes between them: MuJoCo 3.17 and 4.2 differ
    after a few seconds), so Runs, Table 2 and stress plans record it."""
    import mujoco

    return mujoco.__version__
