"""Stand-in answers from each episode's 2-D scan, for trying the pipeline without annotating.

    .venv/bin/python data_tools/scan_answers.py EPISODE_OR_DIR... --out DIR

Writes DIR/<episode>.csv for every episode (an episode directory, or a folder of episodes one
level down), in the CSV format `halo-jax annotate EPISODE --import FILE` reads. It is not a
substitute for a person's answers: it looks only at the scan matched to each frame (frames
without one stay unanswered) and answers with a fixed rule (all thresholds ours):

- left / right: the nearest return between 20 and 70 degrees to that side is farther than
  `--clearance` (default 1.0 m);
- danger: the nearest return within 20 degrees of straight ahead is nearer than `--danger`
  (default 0.5 m); no corrective action is picked;
- accelerate: not in danger and the nearest return ahead is farther than `--ahead` (default
  2.0 m);
- decelerate: the recorded forward speed is above 0.05 m/s (a stopped robot cannot slow down).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from halo_jax.errors import OneLineParser


def scan_answers(ranges: np.ndarray, angles: np.ndarray, v: np.ndarray, *, clearance: float = 1.0,
                 danger: float = 0.5, ahead: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """ranges (T, B) m (NaN = not observed), angles (B,) rad (0 forward, >0 left), v (T,) m/s ->
    answered (T,) bool, answers (T, 5) bool [left, right, decelerate, accelerate, danger]."""
    deg = np.degrees(angles)

    def nearest(lo, hi):
        cols = (deg >= lo) & (deg <= hi)
        sector = np.where(np.isnan(ranges[:, cols]), np.inf, ranges[:, cols])
        return sector.min(axis=1) if cols.any() else np.full(ranges.shape[0], np.inf)

    answered = ~np.all(np.isnan(ranges), axis=1)
    fwd, left, right = nearest(-20, 20), nearest(20, 70), nearest(-70, -20)
    in_danger = fwd < danger
    answers = np.stack([left > clearance, right > clearance, v > 0.05, (fwd > ahead) & ~in_danger,
                        in_danger], axis=-1)
    return answered, answers & answered[:, None]


def answers_csv(answered: np.ndarray, answers: np.ndarray) -> str:
    """The import CSV of `halo-jax annotate --import` (docs/annotate.md): answered rows only."""
    rows = ["frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega"]
    rows += [",".join([str(i), *(str(int(b)) for b in answers[i]), "", ""]) for i in np.flatnonzero(answered)]
    return "\n".join(rows) + "\n"


def _episodes(paths) -> list[Path]:
    from halo_jax.data.episode import is_episode
    from halo_jax.errors import InputError

    found = []
    for raw in paths:
        p = Path(raw)
        if is_episode(p):
            found.append(p)
        elif p.is_dir() and any(is_episode(c) for c in p.iterdir()):
            found.extend(sorted(c for c in p.iterdir() if is_episode(c)))
        else:
            raise InputError(f"{p}: neither an episode nor a folder of episodes")
    return found


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.splitlines()[0])
    p.add_argument("episodes", nargs="+", metavar="EPISODE_OR_DIR")
    p.add_argument("--out", required=True, type=Path, help="folder for the <episode>.csv files (created)")
    p.add_argument("--clearance", type=float, default=1.0, help="m free to a side to allow a turn (ours)")
    p.add_argument("--danger", type=float, default=0.5, help="m ahead below which the frame is danger (ours)")
    p.add_argument("--ahead", type=float, default=2.0, help="m free ahead to allow accelerating (ours)")
    args = p.parse_args(argv)

    from halo_jax.data.episode import read_episode
    from halo_jax.io import atomic_write_text
    from halo_jax.errors import InputError

    try:
        if args.out.exists() and not args.out.is_dir():
            raise InputError(f"--out: {args.out} is not a directory")
        episodes = [read_episode(e) for e in _episodes(args.episodes)]
        for ep in episodes:
            if ep.scan is None:
                raise InputError(f"{ep.path}: no scan.npz; scan_answers needs a scan")
        args.out.mkdir(parents=True, exist_ok=True)
        for ep in episodes:
            answered, ans = scan_answers(ep.scan, ep.scan_angles, ep.v, clearance=args.clearance,
                                         danger=args.danger, ahead=args.ahead)
            out = args.out / f"{ep.path.name}.csv"
            atomic_write_text(out, answers_csv(answered, ans))
            print(f"{out}: {int(answered.sum())} of {len(ep)} frames answered")
    except InputError as err:
        print(f"scan_answers: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
