"""`halo-jax bench WORKLOAD [--json]`: micro-benchmarks (one kernel or step timed, JSON out).

Not `halo-jax benchmark`, which runs the whole pipeline and evaluates closed loop (Table 1).
"""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("bench", help="micro-benchmark: time one kernel or step, print JSON "
                                     "(not the Table 1 run: that is `benchmark`)",
                       description="Micro-benchmark: time one workload (a kernel or a training step; warm-up, "
                                   "then the median of repeated calls) and print one JSON object "
                                   "{workload, value, unit, shapes, device, jax_version}. For the whole "
                                   "pipeline evaluated closed loop (the paper's Table 1) use `halo-jax benchmark`.")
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
