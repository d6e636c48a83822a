"""Planning: the shared navigation costs and the jitted DWA / HALO+DWA planners.

`halo_jax.planning.costs` holds the per-candidate cost terms and the paper's hand-engineered
reward (also used by the offline-RL relabelling); `halo_jax.planning.dwa` the planners and the
kinematic closed loop. Names are exported lazily so importing the package stays cheap.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "CostConfig": "halo_jax.planning.costs",
    "RewardWeights": "halo_jax.planning.costs",
    "NavigationCosts": "halo_jax.planning.costs",
    "navigation_costs": "halo_jax.planning.costs",
    "navigation_costs_from_points": "halo_jax.planning.costs",
    "hand_engineered_reward": "halo_jax.planning.costs",
    "DWAConfig": "halo_jax.planning.dwa",
    "dynamic_window": "halo_jax.planning.dwa",
    "make_dwa": "halo_jax.planning.dwa",
    "make_halo_dwa": "halo_jax.planning.dwa",
    "compile_step": "halo_jax.planning.dwa",
    "make_closed_loop": "halo_jax.planning.dwa",
    "ClosedLoop": "halo_jax.planning.dwa",
    "circle_world_scan": "halo_jax.planning.dwa",
    "circle_world_clearance": "halo_jax.planning.dwa",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'halo_jax.planning' has no attribute {name!r}")
