"""lmap_client: the Python side of lmap.

Present:

- ``lmap_client.envs``: the ``lmap/`` gymnasium environments (stochastic Hopper/Walker2d, HalfCheetah,
  HIV treatment, currency exchange), registered on import;
- ``lmap_client.datasets``: the D4RL HDF5 layout (write, read, validate) and importers (D4RL, 1R2R, Minari);
- ``lmap_client.collection`` and ``python -m lmap_client.collect``: behaviour-policy training (SAC),
  rollouts, replay buffers and the medium / medium-replay / medium-expert recipes;
- ``lmap_client.scores``: D4RL normalised score, CVaR, mean ± standard error;
- ``lmap_client.policy``: the numpy SAC actor;
- ``lmap_client.client``: the planner client (sync ``PlannerClient``, asyncio ``AsyncPlannerClient``, episodes,
  ActStream helpers), ``lmap_client.errors`` (typed errors), ``lmap_client.routing`` (consistent hashing);
  the gRPC stubs are generated from ``proto/`` into ``lmap_client/proto/`` (git-ignored; ``lmap_client.stubs``);
- ``lmap_client.farm`` and ``python -m lmap_client.evaluate``: the evaluation farm (lmap / random / actor
  policies over worker processes or Ray; ``scores`` numbers, latency and iterations per decision).
"""

from . import envs  # noqa: F401  (registers the lmap/ environments)

__version__ = "0.1.0"
