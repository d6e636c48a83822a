"""The navigation simulator: worlds, camera renderer, LiDAR, dynamics, expert, oracle, recording.

A world is a pytree of fixed-size arrays (`halo_jax.sim.world.World`), so that worlds of every
family stack along a batch axis and a whole closed-loop episode is one jitted `lax.scan`
vmapped over trials (`halo_jax.sim.loop`). Submodules are imported on demand.
"""
