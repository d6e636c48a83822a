"""What the reward model's and the policies' trainings share.

* `run`: the run directory (config.json, metrics.jsonl, orbax checkpoints, the resume rule,
  the progress bar with rate and ETA).
* `microbatch`: a batch's gradient accumulated over chunks (`accumulate`).
* `prefetch`: a host thread that gathers the next batches.

The interruption hook, the same for both `fit_reward` and `fit_policy`: `on_step(step)` is
called with the global step after every host call into the compiled training (each optimiser
step for the reward model, each call of K updates for the policies); when it returns True the run
writes a checkpoint and stops, as a killed run resumed later would have.

Names are exported lazily so importing `halo_jax.training` stays cheap.
"""

from __future__ import annotations

from halo_jax._lazy import lazy_exports

_EXPORTS = {
    "RunDir": "halo_jax.training.run",
    "load_checkpoint": "halo_jax.training.run",
    "progress_bar": "halo_jax.training.run",
    "check_out_dir": "halo_jax.training.run",
    "Prefetcher": "halo_jax.training.prefetch",
    "accumulate": "halo_jax.training.microbatch",
}

__getattr__, __all__ = lazy_exports(__name__, _EXPORTS)
