"""PyTorch twins of `motionkit caspr bench` (crates/caspr/src/bench.rs): the reconstruction
CNF of the small preset (ConcatSquash 3 -> 64 -> 64 -> 64 -> 3, softplus, context = [flow
time, 256-d code], RK4 with 4 steps over normalized time, learned end time 0.5) and the host
point operations (farthest point sampling and ball query, written with torch ops as a CPU
PyTorch user without the CUDA extensions runs them).

The exact divergence is computed as motionkit computes it: three tangents pushed through the
layers alongside the activations, not three backward passes. Two forms: `field` multiplies the
values and the tangents in two matmuls per layer (the reference form, row
caspr_cnf_ll_exact_fwd_bwd); `field_packed` stacks them as rows of one [F, N, 4, width] tensor
and multiplies once, as motionkit does since its fused ConcatSquash gating (row
caspr_cnf_ll_exact_fwd_bwd_packed). Same shapes: 5 frames x 1024 points for the
log-likelihood, 2048 points for sampling.
"""
import math
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from harness import bench  # noqa: E402

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(int(os.environ.get("THREADS", os.environ.get("MOTIONKIT_THREADS", os.cpu_count()))))
torch.manual_seed(0)

FRAMES, POINTS, CODE, HIDDEN, STEPS = 5, 1024, 256, [64, 64, 64], 4


class ConcatSquash(nn.Module):
    def __init__(self, i, o, ctx):
        super().__init__()
        self.linear = nn.Linear(i, o)
        self.gate = nn.Linear(ctx, o)
        self.bias = nn.Linear(ctx, o, bias=False)


class Cnf(nn.Module):
    def __init__(self):
        super().__init__()
        widths = [3] + HIDDEN + [3]
        self.layers = nn.ModuleList(
            ConcatSquash(widths[k], widths[k + 1], CODE + 1) for k in range(len(widths) - 1)
        )
        self.sqrt_end = nn.Parameter(torch.tensor([math.sqrt(0.5)]))

    def field(self, s, x, code, trace):
        f, n, _ = x.shape
        ctx = torch.cat([s.reshape(1, 1).expand(f, 1), code], 1)
        v = torch.eye(3).reshape(1, 1, 3, 3).expand(f, n, 3, 3) if trace else None
        h = x
        last = len(self.layers) - 1
        for k, l in enumerate(self.layers):
            gate = torch.sigmoid(l.gate(ctx)).unsqueeze(1)
            u = l.linear(h) * gate + l.bias(ctx).unsqueeze(1)
            if v is not None:
                dv = (v @ l.linear.weight.t()) * gate.unsqueeze(1)
                v = dv * torch.sigmoid(u).unsqueeze(2) if k < last else dv
            h = F.softplus(u) if k < last else u
        tr = None
        if v is not None:
            tr = torch.diagonal(v, dim1=2, dim2=3).sum(-1, keepdim=True)
        return h, tr

    def field_packed(self, s, x, code, trace):
        f, n, _ = x.shape
        ctx = torch.cat([s.reshape(1, 1).expand(f, 1), code], 1)
        p = x.unsqueeze(2)
        if trace:
            p = torch.cat([p, torch.eye(3).reshape(1, 1, 3, 3).expand(f, n, 3, 3)], 2)
        last = len(self.layers) - 1
        for k, l in enumerate(self.layers):
            gate = torch.sigmoid(l.gate(ctx)).reshape(f, 1, 1, -1)
            q = p @ l.linear.weight.t()
            u = (q[:, :, :1] + l.linear.bias) * gate + l.bias(ctx).reshape(f, 1, 1, -1)
            value = F.softplus(u) if k < last else u
            if trace:
                t = q[:, :, 1:] * gate
                p = torch.cat([value, t * torch.sigmoid(u) if k < last else t], 2)
            else:
                p = value
        h = p[:, :, 0]
        tr = torch.diagonal(p[:, :, 1:], dim1=2, dim2=3).sum(-1, keepdim=True) if trace else None
        return h, tr

    def log_likelihood(self, x, code, packed=False):
        field = self.field_packed if packed else self.field
        end = self.sqrt_end ** 2
        y = torch.cat([x, torch.zeros_like(x[..., :1])], 2)

        def rhs(tau, y):
            dx, tr = field(end * tau, y[..., :3], code, True)
            return torch.cat([dx, tr], 2) * end

        y = rk4(rhs, y, 0.0, 1.0)
        z, delta = y[..., :3], y[..., 3]
        return -0.5 * (z ** 2).sum(2) - 1.5 * math.log(2 * math.pi) + delta

    def sample(self, z, code):
        end = self.sqrt_end ** 2
        return rk4(lambda tau, y: self.field(end * tau, y, code, False)[0] * end, z, 1.0, 0.0)


def rk4(f, y, t0, t1):
    h = (t1 - t0) / STEPS
    t = t0
    for _ in range(STEPS):
        k1 = f(t, y)
        k2 = f(t + h / 2, y + k1 * (h / 2))
        k3 = f(t + h / 2, y + k2 * (h / 2))
        k4 = f(t + h, y + k3 * h)
        y = y + (k1 + 2 * k2 + 2 * k3 + k4) * (h / 6)
        t += h
    return y


def cloud(n):
    a, b = torch.rand(n) * 2.4 - 1.2, torch.rand(n) * 2.4 - 1.2
    return torch.stack([0.5 * a.sin(), 0.5 * b.sin(), 2.0 - 0.5 * a.cos() * b.cos()], 1)


def fps(points, count):
    chosen = torch.zeros(count, dtype=torch.long)
    dist = torch.full((points.shape[0],), float("inf"))
    for i in range(1, count):
        dist = torch.minimum(dist, ((points - points[chosen[i - 1]]) ** 2).sum(1))
        chosen[i] = torch.argmax(dist)
    return chosen


def ball_query(points, centres, radius, k):
    d2 = torch.cdist(centres, points) ** 2
    d2 = torch.where(d2 <= radius * radius, d2, torch.full_like(d2, float("inf")))
    _, idx = torch.topk(d2, k, dim=1, largest=False)
    return idx


def main():
    big = cloud(4096)

    def fps_ball():
        centres = big[fps(big, 1024)]
        ball_query(big, centres, 0.1, 32)

    bench("caspr_fps_ball_query", 1, 5, fps_ball)
    cnf = Cnf()
    x = torch.rand(FRAMES, POINTS, 3) * 0.8 - 0.4
    code = torch.randn(FRAMES, CODE) * 0.1

    def ll_step():
        cnf.zero_grad()
        loss = -cnf.log_likelihood(x, code).mean()
        loss.backward()

    bench("caspr_cnf_ll_exact_fwd_bwd", 1, 5, ll_step)

    def ll_step_packed():
        cnf.zero_grad()
        loss = -cnf.log_likelihood(x, code, packed=True).mean()
        loss.backward()

    with torch.no_grad():
        a, b = cnf.log_likelihood(x, code), cnf.log_likelihood(x, code, packed=True)
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4), "the packed field differs"
    bench("caspr_cnf_ll_exact_fwd_bwd_packed", 1, 5, ll_step_packed)
    z = torch.randn(1, 2048, 3)

    def sample():
        with torch.no_grad():
            cnf.sample(z, code[:1]).mean().item()

    bench("caspr_cnf_sample_2048", 1, 5, sample)


if __name__ == "__main__":
    main()
