#!/usr/bin/env python3
"""A complete external planner for `motionkit strive attack --planner exec:...`.

It speaks motionkit's planner protocol (version 1, documented in the crate docs of
motionkit-strive, module `planner::exec`): one JSON object per line on stdin, one answer per
line on stdout. Only the Python standard library is used.

Behaviour ("cautious cruise"): follow the centreline of the car lane nearest to the ego
(taking the straightest successor at forks), keep a target speed of 10 m/s, and brake when
another vehicle is ahead in a 3.5 m wide corridor along the path, keeping a 2 s time gap.

Run it by hand:  printf '%s\n' '{"type":"reset",...}' | python3 cautious.py
"""
import json
import math
import sys

TARGET = 10.0   # m/s
ACC = 2.0       # m/s^2
BRAKE = 6.0     # m/s^2
GAP_S = 2.0     # time gap (s)
MIN_GAP = 6.0   # m, bumper to bumper when stopped


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def project(pts, p):
    """Arc length of the closest point of polyline pts to p, and the distance."""
    best, acc, best_s = float("inf"), 0.0, 0.0
    for (ax, ay), (bx, by) in zip(pts, pts[1:]):
        dx, dy = bx - ax, by - ay
        l2 = dx * dx + dy * dy
        if l2 < 1e-12:
            continue
        t = max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / l2))
        qx, qy = ax + t * dx, ay + t * dy
        d = math.hypot(p[0] - qx, p[1] - qy)
        if d < best:
            best, best_s = d, acc + t * math.sqrt(l2)
        acc += math.sqrt(l2)
    return best_s, best


def point_at(pts, s):
    acc = 0.0
    for (ax, ay), (bx, by) in zip(pts, pts[1:]):
        l = math.hypot(bx - ax, by - ay)
        if acc + l >= s or (bx, by) == tuple(pts[-1]):
            t = (s - acc) / l if l > 0 else 0.0
            return (ax + t * (bx - ax), ay + t * (by - ay)), math.atan2(by - ay, bx - ax)
        acc += l
    return tuple(pts[-1]), 0.0


class Planner:
    def __init__(self):
        self.map_file = None
        self.lanes = []

    def reset(self, msg):
        if msg["map"] != self.map_file:
            with open(msg["map"]) as f:
                self.lanes = json.load(f)["lanes"]
            self.map_file = msg["map"]
        self.length = msg["ego"]["length"]
        x, y, h, s = msg["ego"]["past"][-1]
        self.path = self.make_path(x, y, h)
        self.s, _ = project(self.path, (x, y))

    def make_path(self, x, y, h):
        best, lane = 3.0, None
        for i, ln in enumerate(self.lanes):
            if not ln["cars"]:
                continue
            s, d = project(ln["shape"], (x, y))
            (_, hd) = point_at(ln["shape"], s)
            if d < best and abs(wrap(hd - h)) < math.radians(30):
                best, lane = d, i
        if lane is None:
            return [(x, y), (x + 300 * math.cos(h), y + 300 * math.sin(h))]
        pts, total = [], 0.0
        while lane is not None and total < 250 and len(pts) < 5000:
            shape = self.lanes[lane]["shape"]
            pts.extend(tuple(p) for p in shape if not pts or math.hypot(p[0] - pts[-1][0], p[1] - pts[-1][1]) > 0.05)
            total += sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(shape, shape[1:]))
            end_h = math.atan2(shape[-1][1] - shape[-2][1], shape[-1][0] - shape[-2][0])
            succ = [j for j in self.lanes[lane]["succ"] if self.lanes[j]["cars"]]
            def turn(j):
                sh = self.lanes[j]["shape"]
                return abs(wrap(math.atan2(sh[1][1] - sh[0][1], sh[1][0] - sh[0][0]) - end_h))
            lane = min(succ, key=turn) if succ else None
        if len(pts) < 2:
            pts.append((x + 300 * math.cos(h), y + 300 * math.sin(h)))
        return pts

    def step(self, msg, dt):
        v = msg["ego"][3]
        # nearest vehicle ahead along the path, within a 3.5 m corridor
        gap = float("inf")
        for a in msg["agents"]:
            ax, ay = a["history"][-1][0], a["history"][-1][1]
            s, d = project(self.path, (ax, ay))
            if d < 3.5 and s > self.s:
                gap = min(gap, s - self.s - 0.5 * (self.length + a["length"]))
        want = TARGET if gap > MIN_GAP + GAP_S * v else max(0.0, (gap - MIN_GAP) / GAP_S)
        v = min(v + ACC * dt, want) if want >= v else max(v - BRAKE * dt, want)
        self.s += v * dt
        (x, y), h = point_at(self.path, self.s)
        return [x, y, h, v]


def main():
    planner, dt = Planner(), 0.2
    for line in sys.stdin:
        if not line.strip():
            continue
        msg = json.loads(line)
        kind = msg.get("type")
        if kind == "reset":
            dt = msg["dt"]
            planner.reset(msg)
            print(json.dumps({"type": "ready"}), flush=True)
        elif kind == "step":
            print(json.dumps({"state": planner.step(msg, dt)}), flush=True)
        elif kind == "end":
            continue
        else:
            print(f"cautious.py: unknown message type {kind!r}", file=sys.stderr)


if __name__ == "__main__":
    main()
