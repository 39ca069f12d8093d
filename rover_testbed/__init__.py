"""rover-testbed: a MuJoCo physics testbed for planetary-rover SLAM filters."""

__version__ = "0.1.0"
