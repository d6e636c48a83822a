"""How far the evaluation scenarios' camera frames lie from the training frames in the encoder's
feature space, with the preset's `patchproj` encoder as it is, with a per-image standardisation of
its input (`PatchProjConfig.input_norm = 'per_image'`: the image's own channel means and pixel
std instead of ImageNet's fixed ones) and with a per-patch one (`'per_patch'`, `patchproj_lcn`).

    python experiments/lowlight_features.py --run results/demo --preset demo [--every 5] [--trials 10]

Distance: the RMS over channels of the z-score of a frame's mean-pooled feature, z = (f - mu) / sd
with mu, sd over the training frames (every `--every`-th frame of every episode). Printed per
scenario for the trials' first frames, next to the training frames' own median and 95th
percentile, and the frames' mean pixel value. A scenario whose frames sit far outside the
training spread (z well above the training's 95th percentile) is out of distribution for any
policy on these features. Bad input (no run directory) is one stderr line and exit code 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from halo_jax.errors import OneLineParser


def main(argv=None) -> int:
    ap = OneLineParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--trials", type=int, default=10)
    a = ap.parse_args(argv)
    idx = Path(a.run) / "episodes" / "index.json"
    if not idx.is_file():
        print(f"{idx}: missing (give a benchmark run directory with --run)", file=sys.stderr)
        return 2
    import dataclasses

    import jax

    from halo_jax.benchmark import evaluate as E
    from halo_jax.benchmark.pipeline import make_encoder
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import EvalTransform, eval_transform
    from halo_jax.sim.render import render
    from halo_jax.sim.world import unstack_world

    p = get_preset(a.preset)
    from halo_jax.nn.encoders import PatchProjConfig, PatchProjEncoder

    encoders = {"patchproj": make_encoder(p), "patchproj, input_norm per_image": PatchProjEncoder(
        PatchProjConfig(image_size=p.image_px, input_norm="per_image")), "patchproj_lcn, input_norm per_patch":
        PatchProjEncoder(PatchProjConfig(image_size=p.image_px, input_norm="per_patch"))}
    tr = EvalTransform(resize_short=p.resize_px, crop=p.image_px)
    imgs = []
    for e in json.loads(idx.read_text())["episodes"]:
        ep = read_episode(Path(a.run) / "episodes" / e["episode"])
        imgs += [eval_transform(ep.image(i), tr) for i in range(0, len(ep), a.every)]
    train = np.stack(imgs)
    ev = dataclasses.replace(p.eval, trials=a.trials)
    worlds = E.evaluation_worlds(ev, p.robot_config)
    cam = p.encoder_camera
    keys = jax.random.split(jax.random.key(0), int(worlds.start.shape[0]))
    first = np.stack([np.asarray(render(unstack_world(worlds, i), unstack_world(worlds, i).start, cam, keys[i]))
                      for i in range(int(worlds.start.shape[0]))])
    groups = np.repeat(np.asarray(ev.scenarios), ev.trials)
    out = {"train_mean_pixel": float(train.mean()),
           "eval_mean_pixel": {s: float(first[groups == s].mean()) for s in ev.scenarios}}
    for name, enc in encoders.items():
        def pooled(x):
            return np.concatenate([np.asarray(enc(x[i:i + 64]), np.float32).mean(1) for i in range(0, len(x), 64)])
        ft, fe = pooled(train), pooled(first)
        mu, sd = ft.mean(0), ft.std(0) + 1e-6
        zt = np.sqrt((((ft - mu) / sd) ** 2).mean(1))
        ze = np.sqrt((((fe - mu) / sd) ** 2).mean(1))
        out[name] = {"train_z_median": float(np.median(zt)), "train_z_p95": float(np.percentile(zt, 95)),
                     **{f"{s}_z_median": float(np.median(ze[groups == s])) for s in ev.scenarios}}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
