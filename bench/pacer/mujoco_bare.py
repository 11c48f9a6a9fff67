"""Step an MJCF model bare with MuJoCo's own Python bindings, as `motionkit pacer bench` steps it.

Usage: python bench/pacer/mujoco_bare.py HUMANOID.xml [SECONDS]
Prints one JSON line: {"physics_steps_per_s": ...}. One thread, PD targets held at 0, the
state reset when the pelvis drops below 0.3 m (as the Rust bench does).
"""
import json
import sys
import time

import mujoco


def main():
    path = sys.argv[1]
    seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 3.0
    model = mujoco.MjModel.from_xml_path(path)
    data = mujoco.MjData(model)
    start = time.perf_counter()
    steps = 0
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            mujoco.mj_step(model, data)
        steps += 100
        if data.qpos[2] < 0.3:
            mujoco.mj_resetData(model, data)
    rate = steps / (time.perf_counter() - start)
    print(json.dumps({"physics_steps_per_s": rate, "mujoco": mujoco.__version__}))


if __name__ == "__main__":
    main()
