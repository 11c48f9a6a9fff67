#!/usr/bin/env python3
"""Pedestrian crowds from an independent simulator (PySocialForce 1.1.2, PyPI, MIT), written
the way users bring their own recordings: one ETH/UCY text file per scene (`frame id x y`,
frames numbered at 25 fps and annotated every 10th frame, i.e. 2.5 Hz, as ETH's files are),
and the scene's walls as WKT. `motionkit trace data import` turns each into a scene.

Each scene is a corridor (4 to 8 m wide, 24 m long, sometimes with a pillar) with 6 to 14
pedestrians walking in both directions, some in pairs (social groups). Simulated in 0.1 s steps for
24 s; a pedestrian leaves the recording when it reaches its goal past the corridor's end.

    pip install pysocialforce==1.1.2
    python3 tools/crowds/socialforce_crowds.py --out DIR --scenes 40 --seed 1

Every scene draws from the seed and its own index.
"""

import argparse
import logging
import os
import tempfile

import numpy as np
import pysocialforce as psf

# pysocialforce turns on DEBUG logging for everything, numba's compiler included
logging.getLogger().setLevel(logging.WARNING)
for name in ("numba", "pysocialforce"):
    logging.getLogger(name).setLevel(logging.WARNING)

# PySocialForce's PedState reads `step_width` from the top level of its config (the default
# config has it only under [scene], so PedState falls back to 0.4 s steps, where the social
# forces make walkers zigzag). Simulate at 0.1 s and annotate every 4th step (2.5 Hz).
CONFIG = "step_width = 0.1\n"
STEPS = 240  # 24 s
EVERY = 4


def corridor(rng):
    width = rng.uniform(4.0, 8.0)
    half = width / 2
    walls = [(-12.0, 12.0, -half, -half), (-12.0, 12.0, half, half)]
    if rng.random() < 0.5:
        cx, cy, s = rng.uniform(-3, 3), rng.uniform(-half + 1.5, half - 1.5), rng.uniform(0.4, 0.8)
        walls += [
            (cx - s, cx + s, cy - s, cy - s),
            (cx + s, cx + s, cy - s, cy + s),
            (cx + s, cx - s, cy + s, cy + s),
            (cx - s, cx - s, cy + s, cy - s),
        ]
    return half, walls


def pedestrians(rng, half):
    n = int(rng.integers(6, 15))
    state, groups, k = [], [], 0
    while k < n:
        direction = 1.0 if rng.random() < 0.5 else -1.0
        size = 2 if (rng.random() < 0.3 and k + 2 <= n) else 1
        x0 = -direction * rng.uniform(5.0, 11.0)
        y0 = rng.uniform(-half + 0.6, half - 0.6)
        speed = float(np.clip(rng.normal(1.1, 0.2), 0.6, 1.6))
        members = []
        for m in range(size):
            y = float(np.clip(y0 + 0.7 * m, -half + 0.5, half - 0.5))
            x = x0 - direction * 0.3 * m
            state.append([x, y, direction * speed, 0.0, direction * 14.0, y])
            members.append(k)
            k += 1
        if size > 1:
            groups.append(members)
    return np.array(state, dtype=float), groups


def simulate(rng, config):
    half, walls = corridor(rng)
    state, groups = pedestrians(rng, half)
    sim = psf.Simulator(state, groups=groups, obstacles=walls, config_file=config)
    sim.step(STEPS)
    states, _ = sim.get_states()  # [steps + 1, n, 7]
    return states, walls


def write_scene(out, name, states, walls):
    lines = []
    for step in range(0, states.shape[0], EVERY):
        frame = step // EVERY * 10
        for pid in range(states.shape[1]):
            x, y = states[step, pid, 0], states[step, pid, 1]
            if abs(x) > 12.0:  # left the corridor: past the recording's edge
                continue
            lines.append(f"{frame} {pid + 1} {x:.3f} {y:.3f}")
    with open(os.path.join(out, f"{name}.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(out, f"{name}.wkt"), "w") as f:
        for x0, x1, y0, y1 in walls:
            f.write(f"LINESTRING ({x0:.3f} {y0:.3f}, {x1:.3f} {y1:.3f})\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(CONFIG)
        config = f.name
    try:
        for i in range(a.scenes):
            rng = np.random.default_rng([a.seed, i])
            states, walls = simulate(rng, config)
            write_scene(a.out, f"corridor{i:03d}", states, walls)
    finally:
        os.unlink(config)
    print(f"wrote {a.scenes} scenes to {a.out}")


if __name__ == "__main__":
    main()
