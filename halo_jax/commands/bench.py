"""`halo-jax bench WORKLOAD [--json]`."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("bench", help="time a workload (warm-up, then the median of repeated calls)",
                       description="Time a workload and print one JSON object "
                                   "{workload, value, unit, shapes, device, jax_version}.")
    p.add_argument("workload", nargs="?", help="workload name (omit with --list)")
    p.add_argument("--json", action="store_true", help="print only the JSON object (default prints it too)")
    p.add_argument("--list", action="store_true", help="list the workloads and exit")
    p.set_defaults(func=run)


def run(args) -> int:
    from halo_jax.bench import run_workload, workloads
    from halo_jax.errors import InputError

    if args.list or args.workload is None:
        if not args.list:
            raise InputError("name a workload (or pass --list)")
        for name, fn in sorted(workloads().items()):
            print(f"{name}: {(fn.__doc__ or '').strip().splitlines()[0]}")
        return 0
    print(json.dumps(run_workload(args.workload)))
    return 0
