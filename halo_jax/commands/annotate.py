"""`halo-jax annotate EPISODE_DIR [--port P] [--host H] [--import FILE] [--export FILE]`."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser(
        "annotate", help="answer the five questions per frame in a browser (a local web page)",
        description="Serve a page to answer, per frame, whether the robot can turn left, turn "
                    "right, decelerate, accelerate, and whether it is in danger (then pick a "
                    "corrective action). Every answer is saved at once in EPISODE_DIR/answers.json "
                    "(with an append-only log); reopening resumes at the first unanswered frame. "
                    "With --import/--export, copy answers in or out and exit without serving.")
    p.add_argument("episode", metavar="EPISODE_DIR", help="an episode directory (from `halo-jax extract`)")
    p.add_argument("--port", type=int, default=8765, help="port to listen on (default 8765; 0 picks one)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1; on a remote machine use an SSH "
                        "tunnel rather than 0.0.0.0: the page has no authentication)")
    p.add_argument("--camera", choices=["jackal", "spot", "d435i"], default=None,
                   help="camera preset for the projected trajectories (default: meta.json's 'camera')")
    p.add_argument("--import", dest="import_file", metavar="FILE",
                   help="merge answers from FILE (.csv or .json) into the episode's answers, then exit")
    p.add_argument("--export", dest="export_file", metavar="FILE",
                   help="write the episode's answers to FILE (.csv or .json), then exit")
    p.add_argument("--verbose", action="store_true", help="log every HTTP request")
    p.set_defaults(func=run)


def run(args) -> int:
    import math
    import os
    from pathlib import Path

    from halo_jax.data.answers import AnswerStore, export_answers, import_answers, read_answers
    from halo_jax.data.episode import read_episode
    from halo_jax.errors import InputError

    episode_dir = Path(args.episode)
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port: expected 0..65535, got {args.port}")
    if args.import_file or args.export_file:
        episode = read_episode(episode_dir)
        if args.export_file:
            # Refuse a bad target before importing anything: the import must not half-happen.
            target = Path(args.export_file)
            if target.is_dir():
                raise InputError(f"--export: {target} is a directory; expected the answers file to "
                                 "write (.csv or .json)")
            if target.suffix.lower() not in (".csv", ".json"):
                raise InputError(f"--export: {target}: unknown answers file type "
                                 f"{target.suffix or '(none)'!r}; expected .csv or .json")
        if args.import_file:
            imported = import_answers(args.import_file, len(episode))
            store = AnswerStore(episode_dir, len(episode), source="import")
            frames = [int(i) for i in imported.answered.nonzero()[0]]
            store.set_many([(i, imported.answers[i].tolist(),
                             None if math.isnan(imported.corrective[i][0])
                             else imported.corrective[i].tolist()) for i in frames])
            print(f"imported {len(frames)} answered frames from {args.import_file} into {episode_dir}")
        if args.export_file:
            # Reading needs no lock: export leaves the (possibly read-only) episode untouched.
            answers = read_answers(episode_dir, num_frames=len(episode))
            export_answers(answers, args.export_file)
            print(f"exported {int(answers.answered.sum())} answered frames of {len(answers)} to {args.export_file}")
        return 0

    from halo_jax.annotate.server import make_server

    server = make_server(episode_dir, host=args.host, port=args.port, camera=args.camera,
                         quiet=not args.verbose)
    session = server.session
    host, port = server.server_address[:2]
    shown = f"[{host}]" if ":" in host else host
    session.lock.set_owner(f"pid {os.getpid()} serving http://{shown}:{port}/")
    p = session.progress()
    print(f"annotating {episode_dir} ({p['answered']}/{p['total']} frames answered, camera "
          f"{session.camera_name}{'; ' + session.camera_note if session.camera_note else ''})")
    print(f"open http://{shown}:{port}/  (Ctrl-C to stop; every answer is already saved)", flush=True)
    _stop_on_signals()
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        print("stopped; answers are in", episode_dir / "answers.json")
    finally:
        server.server_close()
        session.close()
    return 0


def _stop_on_signals() -> None:
    """Ctrl-C (SIGINT) and `kill` (SIGTERM) stop the server cleanly (lock released, exit 0).

    A process started from a script's background job inherits SIGINT *ignored*, and Python then
    installs no KeyboardInterrupt handler; a server that ignored Ctrl-C and `kill -INT` would be
    surprising, so both signals are set here (main thread only: signal handlers live there)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
