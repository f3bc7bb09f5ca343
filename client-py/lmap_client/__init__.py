"""lmap_client: the Python side of lmap.

Present:

- ``lmap_client.envs``: the ``lmap/`` gymnasium environments (stochastic Hopper/Walker2d, HalfCheetah,
  HIV treatment, currency exchange), registered on import;
- ``lmap_client.datasets``: the D4RL HDF5 layout (write, read, validate) and importers (D4RL, 1R2R, Minari);
- ``lmap_client.collection`` and ``python -m lmap_client.collect``: behaviour-policy training (SAC),
  rollouts, replay buffers and the medium / medium-replay / medium-expert recipes;
- ``lmap_client.scores``: D4RL normalised score, CVaR, mean ± standard error;
- ``lmap_client.policy``: the numpy SAC actor.

Not yet written (they need the server's gRPC proto, which does not exist yet): the planner client
(generated stubs go to ``lmap_client/proto/``, git-ignored, and the client to ``lmap_client/client.py``)
and the evaluation farm (``lmap_client/farm.py``) that runs episodes against the server and reports
``scores.summarize`` numbers.
"""

from . import envs  # noqa: F401  (registers the lmap/ environments)

__version__ = "0.1.0"
