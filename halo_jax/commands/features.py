"""`halo-jax features EPISODE... [--weights FILE] [--encoder NAME] [--batch N] [--pos-interp RULE]
[--force]`: frozen patch features (T, 256, 384) float16 per episode (see docs/encoder.md)."""

from __future__ import annotations

ENCODER_CHOICES = ("dinov2_vits14", "dinov2_vitb14", "dinov2_vitl14", "patchproj", "patchproj_std", "patchproj_lcn",
                  "patchproj_smooth", "patchproj_ground")  # = nn.encoders.ENCODER_NAMES


def register(sub) -> None:
    p = sub.add_parser(
        "features", help="encode episodes' frames into frozen DINOv2 patch features",
        description="Run every frame of each episode through DINOv2's eval transform (short side "
                    "256, centre crop 224) and a frozen encoder; store float16 (T, 256, D) as "
                    "features.npy + features.json in the episode. Resumable: a killed run "
                    "continues where it stopped; finished episodes are skipped.")
    p.add_argument("episodes", nargs="+", metavar="EPISODE",
                   help="episode directories, or folders holding episodes (one level down)")
    p.add_argument("--weights", metavar="FILE", default=None,
                   help="DINOv2 weights: official dinov2_vits14_pretrain.pth or Hugging Face "
                        "model.safetensors (or its directory); not for patchproj")
    p.add_argument("--encoder", default="dinov2_vits14", metavar="NAME",
                   help=f"one of {', '.join(ENCODER_CHOICES)} (default dinov2_vits14; patchproj "
                        "is a cheap built-in for demos)")
    p.add_argument("--batch", type=int, default=8, metavar="N", help="frames per encoder call (default 8)")
    p.add_argument("--pos-interp", default="auto", choices=["auto", "official", "transformers"],
                   help="positional-grid resize rule; auto: official for .pth, transformers for safetensors")
    p.add_argument("--force", action="store_true", help="replace complete features of another encoder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _episodes(paths) -> list:
    from pathlib import Path

    from halo_jax.data.episode import is_episode
    from halo_jax.errors import InputError

    found = []
    for raw in paths:
        path = Path(raw)
        if is_episode(path) or (not path.name.startswith(".") and (path / "meta.json").is_file()):
            found.append(path)  # a damaged meta.json is reported by read_episode, naming the field
        elif path.is_dir():
            children = sorted(c for c in path.iterdir() if c.is_dir() and is_episode(c))
            if not children:
                raise InputError(f"{path}: neither an episode nor a folder of episodes")
            found.extend(children)
        else:
            raise InputError(f"{path}: no such episode directory")
    return found


def run(args) -> int:
    import sys
    import time

    from halo_jax.data.episode import read_episode
    from halo_jax.data.features import write_features
    from halo_jax.errors import InputError
    from halo_jax.nn import encoders

    if args.batch < 1:
        raise InputError(f"--batch: must be >= 1, got {args.batch}")
    if args.encoder not in encoders.ENCODER_NAMES:
        raise InputError(f"--encoder: unknown encoder {args.encoder!r}; available: {', '.join(encoders.ENCODER_NAMES)}")
    episodes = [read_episode(p) for p in _episodes(args.episodes)]  # every input checked before work starts
    pos_interp = "none" if args.encoder.startswith("patchproj") and args.pos_interp == "auto" else args.pos_interp
    encoder = encoders.load(args.encoder, args.weights, pos_interp=pos_interp)
    total = sum(len(e) for e in episodes)

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    show = not args.no_progress and sys.stderr.isatty()
    progress = Progress(TextColumn("[bold]features[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[rate]}"), TimeRemainingColumn(), disable=not show)
    t0 = time.perf_counter()
    encoded = 0
    with progress:
        task = progress.add_task("", total=total, rate="")
        for ep in episodes:
            progress.update(task, description=ep.path.name)
            t_ep = time.perf_counter()

            def on_frames(n):
                progress.advance(task, n)
                rate = progress.tasks[0].speed
                progress.update(task, rate=f"{rate:.1f} images/s" if rate else "")

            meta = write_features(ep, encoder, batch=args.batch, force=args.force, on_frames=on_frames)
            if meta.get("skipped"):
                line = f"{ep.path}: {len(ep)} frames: features already complete ({meta['encoder']})"
            else:
                dt = time.perf_counter() - t_ep
                encoded += len(ep)
                line = (f"{ep.path}: {len(ep)} frames -> features.npy {tuple(meta['shape'])} "
                        f"{meta['encoder']} ({meta['pos_interp']}), {len(ep) / max(dt, 1e-9):.1f} images/s")
            progress.console.print(line, markup=False, highlight=False, soft_wrap=True)
    # Exit 0 promises every episode has complete features: check what is on disk, not what we did.
    from halo_jax.data.features import read_features

    for ep in episodes:
        read_features(ep.path, expect_encoder=encoder.name)
    dt = time.perf_counter() - t0
    print(f"{len(episodes)} episode(s), {total} frames, {encoded} encoded with {encoder.name} "
          f"in {dt:.1f} s ({encoded / max(dt, 1e-9):.1f} images/s)", flush=True)
    return 0
