"""Timing protocol shared by the PyTorch benchmark twins: warm-up, repetitions, median/min/max,
printed in the format of motionkit's Rust harness so that the compare scripts can join them."""
import sys
import time


def bench(name, warmup, reps, f, width=32):
    flt = sys.argv[1] if len(sys.argv) > 1 else None
    if flt and flt not in name:
        return
    for _ in range(warmup):
        f()
    ts = []
    for _ in range(reps):
        s = time.perf_counter()
        f()
        ts.append((time.perf_counter() - s) * 1e3)
    ts.sort()
    print(f"bench {name:<{width}} median_ms={ts[len(ts)//2]:>9.3f} min_ms={ts[0]:>9.3f} max_ms={ts[-1]:>9.3f} reps={reps}")
