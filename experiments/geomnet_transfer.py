"""Does GeomNet see the evaluation scenarios' geometry? Its features against the privileged ones.

    python experiments/geomnet_transfer.py --bundle results/x/bundles/geomnet.msgpack \
        [--preset standard] [--layouts 5] [--poses 3]

GeomNet (`halo_jax.nn.geomnet`) is trained on the training drives' frames only. For each
evaluation scenario, `--layouts` of its trial worlds (the preset's protocol: the first trials,
one per layout) are rendered from `--poses` poses each (the start, then 2 m on along the start
heading, then 4 m) as the closed loop renders them (the scenario's light and, in low light,
sensor noise with a fixed key), and the renderer's geometry of the same views is pooled into
the privileged features (`halo_jax.sim.privileged`). Printed (JSON) per scenario:
`geomnet_metrics` of GeomNet's features of the images against the privileged features (the mean
depth's error in m, the share of patches whose largest class is right, the glass patches'
recall and precision) and the share of patches of each true class that GeomNet names right.
Reads the evaluation worlds, trains nothing: a measurement of how far GeomNet's training
carries.

Bad input (an unknown preset, a count below 1, a bundle that is missing, damaged or made for
another image size) is one stderr line and exit code 2.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from halo_jax.errors import InputError, OneLineParser, count


def views(preset, layouts: int, poses: int):
    """{scenario: (images uint8 (F, S, S, 3), privileged features (F, P, 13))} in the encoder's view."""
    from halo_jax.benchmark.evaluate import probe_views
    from halo_jax.sim.privileged import PrivilegedConfig, PrivilegedEncoder, geometry_image
    from halo_jax.sim.render import render

    cam = preset.encoder_camera
    privileged = PrivilegedEncoder(PrivilegedConfig(image_size=preset.image_px))  # the privileged rung's own
    out: dict[str, tuple[list, list]] = {}
    for scenario, w, pose, key in probe_views(preset, layouts, poses):
        images, feats = out.setdefault(scenario, ([], []))
        images.append(np.asarray(render(w, pose, cam, key)))
        feats.append(np.asarray(privileged(geometry_image(w, pose, cam)[None]))[0])
    return {scenario: (np.stack(i), np.stack(f)) for scenario, (i, f) in out.items()}


def class_recalls(predicted, targets) -> dict:
    """{class name: share of the patches whose largest true class it is that GeomNet names so}."""
    from halo_jax.sim.render import SURFACE_NAMES

    pc, tc = predicted[..., 4:].argmax(-1), targets[..., 4:].argmax(-1)
    return {name: float((pc[tc == c] == c).mean()) for c, name in enumerate(SURFACE_NAMES) if (tc == c).any()}


def main(argv=None) -> int:
    ap = OneLineParser(prog="geomnet_transfer.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", required=True, help="a GeomNet bundle (a run's bundles/geomnet.msgpack)")
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--layouts", type=count, default=5)
    ap.add_argument("--poses", type=count, default=3)
    a = ap.parse_args(argv)
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.export import load_encoder_bundle
    from halo_jax.nn.geomnet import geomnet_metrics
    from halo_jax.sim.privileged import PrivilegedConfig

    try:
        preset = get_preset(a.preset)
        enc = load_encoder_bundle(a.bundle)
        if enc.image_size != preset.image_px:
            raise InputError(f"{a.bundle}: GeomNet reads {enc.image_size} px images, the {preset.name} preset "
                             f"renders {preset.image_px} px")
    except InputError as e:
        print(f"geomnet_transfer.py: {e}", file=sys.stderr)
        return 2
    result = {"preset": preset.name, "bundle": str(a.bundle), "layouts": a.layouts, "poses": a.poses}
    for scenario, (images, feats) in views(preset, a.layouts, a.poses).items():
        pred = np.asarray(enc(images))
        result[scenario] = {**geomnet_metrics(pred, feats, PrivilegedConfig().max_depth_m),
                            "class_recall": class_recalls(pred, feats)}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
