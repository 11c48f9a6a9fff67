#!/usr/bin/env python3
"""STRIVE scenarios at scale with Ray: map the shards over a cluster, then merge.

    python3 examples/scale-out/ray_attack.py --shards 16 --scenes 400 --out out/attack
    python3 examples/scale-out/ray_attack.py --local --shards 2 --scenes 4 --out out/attack

Each shard is one `motionkit strive attack --shard I/N` process (the binary must be on PATH
of every node, or given with --motionkit, and --out on a shared file system). A shard that
was interrupted continues with --resume. --local runs the shards in a process pool on this
machine instead of Ray (no Ray needed), which is how the repository tests this script.
"""
import argparse
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor


def shard_command(a, i):
    out = os.path.join(a.out, f"shard-{i}")
    cmd = [a.motionkit, "-q", "--threads", str(a.threads), "--seed", str(a.seed),
           "strive", "attack", "--planner", a.planner, "--scenes", str(a.scenes),
           "--shard", f"{i}/{a.shards}", "--out", out] + a.extra
    if os.path.exists(os.path.join(out, "summary.json")):
        cmd.append("--resume")
    return cmd


def run_shard(cmd):
    done = subprocess.run(cmd, capture_output=True, text=True)
    return done.returncode, done.stdout + done.stderr


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shards", type=int, default=8)
    p.add_argument("--scenes", type=int, default=200)
    p.add_argument("--planner", default="rule")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="CPU threads per shard")
    p.add_argument("--out", default="out/attack")
    p.add_argument("--motionkit", default="motionkit")
    p.add_argument("--local", action="store_true", help="a local process pool instead of Ray")
    p.add_argument("extra", nargs="*", help="more `strive attack` options, after --")
    a = p.parse_args()
    cmds = [shard_command(a, i) for i in range(a.shards)]
    if a.local:
        with ThreadPoolExecutor(max_workers=max(1, (os.cpu_count() or 2) // a.threads)) as pool:
            results = list(pool.map(run_shard, cmds))
    else:
        import ray  # only needed on a cluster
        ray.init()
        remote = ray.remote(num_cpus=a.threads)(run_shard)
        results = ray.get([remote.remote(c) for c in cmds])
    failed = [(i, log) for i, (code, log) in enumerate(results) if code != 0]
    for i, log in failed:
        print(f"shard {i}/{a.shards} failed:\n{log}", file=sys.stderr)
    if failed:
        sys.exit(1)
    merged = os.path.join(a.out, "all")
    shards = [os.path.join(a.out, f"shard-{i}") for i in range(a.shards)]
    code = subprocess.run([a.motionkit, "-q", "merge", "--from", *shards, "--out", merged]).returncode
    sys.exit(code)


if __name__ == "__main__":
    main()
