"""Does the encoder see the same scene in the dark? Token similarity under the low-light rendering.

    python experiments/encoder_noise.py [--preset demo] [--encoders patchproj_std,patchproj_smooth]
                                        [--layouts 5] [--poses 3]

For each evaluation scenario, `--layouts` of its trial worlds (the preset's protocol: the first
trials, one per layout) are rendered from `--poses` poses each (the start, then 2 m on along the
start heading, then 4 m), once as the scenario renders them (its light level and, in low light,
sensor noise with a fixed key) and once at light 1 without noise. Printed per encoder and
scenario (JSON): the mean over patches and frames of the cosine between a patch's token in the
two renderings ("degraded_vs_clean"), and the mean cosine between the same patch of two
different clean frames ("between_frames", the frame three further on). An encoder whose
degraded tokens lie further from their clean selves than another frame's tokens do cannot tell
a dark scene's layout from its noise.

Bad input (an unknown preset, an encoder that is not a built-in patchproj, a count below 1) is
one stderr line and exit code 2.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from halo_jax.errors import InputError, OneLineParser, count


def frames(preset, layouts: int, poses: int):
    """{scenario: (degraded uint8 (F, S, S, 3), clean uint8 (F, S, S, 3))} in the encoder's view."""
    import jax.numpy as jnp

    from halo_jax.benchmark.evaluate import probe_views
    from halo_jax.sim.render import render

    cam = preset.encoder_camera
    out: dict[str, tuple[list, list]] = {}
    for scenario, w, pose, key in probe_views(preset, layouts, poses):
        degraded, clean = out.setdefault(scenario, ([], []))
        degraded.append(np.asarray(render(w, pose, cam, key)))
        clean.append(np.asarray(render(w.replace(light=jnp.float32(1.0), noise=jnp.float32(0.0)), pose, cam)))
    return {scenario: (np.stack(d), np.stack(c)) for scenario, (d, c) in out.items()}


def _cosine(a, b):
    return float(np.mean((a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))))


def similarities(encoder, degraded, clean) -> dict:
    fd, fc = np.asarray(encoder(degraded), np.float64), np.asarray(encoder(clean), np.float64)
    out = {"degraded_vs_clean": _cosine(fd, fc)}
    if len(fc) > 3:
        out["between_frames"] = _cosine(fc, np.roll(fc, 3, axis=0))
    return out


def main(argv=None) -> int:
    ap = OneLineParser(prog="encoder_noise.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--encoders", default="patchproj_std,patchproj_smooth")
    ap.add_argument("--layouts", type=count, default=5)
    ap.add_argument("--poses", type=count, default=3)
    a = ap.parse_args(argv)
    from halo_jax.benchmark.presets import get_preset
    from halo_jax.nn.encoders import PATCHPROJ_ENCODERS, PatchProjEncoder, patchproj_config

    try:
        preset = get_preset(a.preset)
        names = [n.strip() for n in a.encoders.split(",") if n.strip()]
        bad = [n for n in names if n not in PATCHPROJ_ENCODERS] or ([] if names else ["(none)"])
        if bad:
            raise InputError(f"--encoders: {bad[0]!r} is not one of {', '.join(PATCHPROJ_ENCODERS)}")
    except InputError as e:
        print(f"encoder_noise.py: {e}", file=sys.stderr)
        return 2
    rendered = frames(preset, a.layouts, a.poses)
    result = {"preset": preset.name, "layouts": a.layouts, "poses": a.poses,
              "mean_pixel": {s: {"degraded": float(d.mean()), "clean": float(c.mean())} for s, (d, c) in rendered.items()}}
    for name in names:
        enc = PatchProjEncoder(patchproj_config(name, preset.image_px))
        result[name] = {s: similarities(enc, d, c) for s, (d, c) in rendered.items()}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
