"""The annotation tool: a local web page for answering the five questions per frame.

`halo_jax.annotate.server` holds the JSON API and serves the static page in `static/`;
`halo_jax.annotate.trajectories` projects the action grid's trajectories into a frame.
The answers themselves live in `halo_jax.data.answers`.
"""
