"""How many torch threads a training step should use, on a quiet machine and beside another busy process.

On a machine with few cores, OpenMP threads that must wait for a core each time they meet at a barrier make a
parallel region as slow as its slowest thread: one other busy process on a 2-core machine can make a 2-thread
torch job many times slower than the same job at 1 thread. This script measures it instead of guessing: the tiny
training steps of ``bench_training.py`` (the real ``Runner.train`` loop, one process per case) at each thread
count, first with nothing else running, then beside ``--busy`` processes that each keep one core busy (a 1-thread
matrix-multiply loop, the kind of load another training run or a test suite is), side by side in one run.
It then prints what ``train.py --threads auto`` (the default) picks in each situation: as many threads as cores
not taken by other running processes (``nsmae.runner.cli.auto_threads``).

Run: ``.venv/bin/python benchmarks/bench_threads.py [--config CONFIG] [--threads 1 2] [--busy 1] [--iters 8]``
(about 4 minutes on 2 cores). It must start on an otherwise quiet machine: its "quiet" rows are only that if
nothing else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

BURN = ("import torch, time\n"
        "torch.set_num_threads(1)\n"
        "a = torch.randn(512, 512)\n"
        "while True:\n"
        "    a = torch.tanh(a @ a)\n")


def _run_case(spec: dict, env: dict) -> dict:
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_training.py"), "--child", json.dumps(spec)],
                       capture_output=True, text=True, env=env, cwd=REPO)
    line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
    if r.returncode != 0 or not line:
        raise SystemExit(f"bench_threads: {spec['config']} at {spec['threads']} threads failed (exit "
                         f"{r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads(line[-1][len("RESULT "):])


def main(argv=None) -> int:
    from bench_paper_configs import _machine
    from bench_training import _ensure_tiny_data

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/bevfusion/bevfusion-tiny_synthetic.py")
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    p.add_argument("--busy", type=int, default=1, help="busy 1-thread processes beside the job in the busy rows")
    p.add_argument("--iters", type=int, default=8)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--json", help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    from nsmae.runner.cli import auto_threads

    cores = os.cpu_count() or 1
    print(f"# threads of a training step; machine: {_machine(max(args.threads))}; config {args.config}",
          flush=True)
    env = dict(os.environ, PYTHONPATH=str(REPO / "plugin") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               CUDA_VISIBLE_DEVICES="")
    env.pop("OMP_NUM_THREADS", None)  # each case sets its own thread count
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_threads_") as tmp:
        data = Path(tmp) / "synthetic"
        _ensure_tiny_data(data)
        for busy in (0, args.busy):
            burners = [subprocess.Popen([sys.executable, "-c", BURN], env=dict(env, OMP_NUM_THREADS="1"))
                       for _ in range(busy)]
            try:
                time.sleep(2.0 if busy else 0.0)  # let the load average see them
                picked = auto_threads()
                for n in args.threads:
                    spec = dict(config=args.config, size="tiny", data=str(data), warmup=args.warmup,
                                iters=args.iters, threads=n, device="cpu", overrides={})
                    res = _run_case(spec, env)
                    rows.append(dict(busy=busy, threads=n, s_per_iter=res["s_per_iter"], auto=picked))
                    print(f"{'quiet' if not busy else f'beside {busy} busy process(es)'}: {n} thread(s): "
                          f"{res['s_per_iter']:.2f} s/iter", flush=True)
            finally:
                for b in burners:
                    b.kill()
                    b.wait()
    print(f"\n{cores} cores. s / iteration of the training step (lower is better):\n")
    print("| machine | " + " | ".join(f"{n} thread{'s' * (n > 1)}" for n in args.threads) + " | fastest | "
          "`--threads auto` picks |")
    print("|" + " --- |" * (len(args.threads) + 3))
    for busy in (0, args.busy):
        sel = [r for r in rows if r["busy"] == busy]
        best = min(sel, key=lambda r: r["s_per_iter"])
        label = "quiet" if not busy else f"{busy} other busy process{'es' * (busy > 1)}"
        print(f"| {label} | " + " | ".join(f"{r['s_per_iter']:.2f}" for r in sel) + f" | {best['threads']} | "
              f"{sel[0]['auto']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
