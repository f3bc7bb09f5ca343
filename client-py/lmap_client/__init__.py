"""lmap_client: the Python side of lmap (environments, data collection, the planner client)."""

from . import envs  # noqa: F401  (registers the lmap/ environments)

__version__ = "0.1.0"
