"""PyTorch twins of the motionkit-core benchmarks (crates/core/benches/blocks.rs).

Same shapes, same layer order, same timing protocol (warm-up, repetitions, median/min/max),
CPU only, thread count from $MOTIONKIT_THREADS (default: all cores). Prints lines in the
format of the Rust harness so that bench/compare.sh can join them.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from harness import bench  # noqa: E402

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(int(os.environ.get("MOTIONKIT_THREADS", os.cpu_count())))
torch.manual_seed(0)


def mlp_step():
    layers = []
    for i in range(4):
        layers.append(nn.Linear(512, 512))
        if i < 3:
            layers.append(nn.ReLU())
    m = nn.Sequential(*layers)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    x, y = torch.randn(256, 512), torch.randn(256, 512)

    def f():
        opt.zero_grad()
        loss = ((m(x) - y) ** 2).mean()
        loss.backward()
        opt.step()
    return f


class TemporalBlock(nn.Module):
    def __init__(self, cin, cout, cond):
        super().__init__()
        self.conv1 = nn.Conv1d(cin, cout, 5, padding=2)
        self.norm1 = nn.GroupNorm(8, cout)
        self.conv2 = nn.Conv1d(cout, cout, 5, padding=2)
        self.norm2 = nn.GroupNorm(8, cout)
        self.cond = nn.Linear(cond, cout)
        self.res = nn.Conv1d(cin, cout, 1)

    def forward(self, x, c):
        h = F.mish(self.norm1(self.conv1(x)))
        h = h + self.cond(F.mish(c))[:, :, None]
        h = F.mish(self.norm2(self.conv2(h)))
        return h + self.res(x)


def temporal_step():
    b = TemporalBlock(64, 128, 128)
    down = nn.Conv1d(128, 128, 3, stride=2, padding=1)
    x, c = torch.randn(64, 64, 50), torch.randn(64, 128)

    def f():
        b.zero_grad()
        loss = (down(b(x, c)) ** 2).mean()
        loss.backward()
    return f


class SkipMlp(nn.Module):
    def __init__(self, widths, skip, groups):
        super().__init__()
        self.layers = nn.ModuleList(
            [nn.Linear(widths[i] + (skip if i > 0 else 0), widths[i + 1]) for i in range(len(widths) - 1)])
        self.norms = nn.ModuleList([nn.GroupNorm(groups, w) for w in widths[1:-1]])

    def forward(self, x, z):
        h = self.layers[0](x)
        for i in range(1, len(self.layers)):
            h = F.relu(self.norms[i - 1](h))
            h = self.layers[i](torch.cat([h, z], 1))
        return h


def rollout(batch):
    m = SkipMlp([387, 1024, 1024, 512, 339], 48, 16)
    x0 = torch.randn(batch, 339)
    zs = [torch.randn(batch, 48) for _ in range(90)]

    def f():
        m.zero_grad()
        x = x0
        for z in zs:
            x = x + m(torch.cat([x, z], 1), z) * 0.01
        (x ** 2).mean().backward()
    return f


def map_encoder_step():
    # the TRACE small map CNN (core::nn::map::MapEncoder): 3x3 stride-2 convs 1 -> 16 -> 32
    # with GroupNorm(8) + ReLU, then a 1x1 conv to 32 features, over a batch of 64x64 rasters
    m = nn.Sequential(nn.Conv2d(1, 16, 3, 2, 1), nn.GroupNorm(8, 16), nn.ReLU(),
                      nn.Conv2d(16, 32, 3, 2, 1), nn.GroupNorm(8, 32), nn.ReLU(), nn.Conv2d(32, 32, 1))
    x = torch.randn(64, 1, 64, 64)

    def f():
        m.zero_grad()
        (m(x) ** 2).mean().backward()
    return f


def linear_b16_step():
    # one 1072 -> 1024 layer of the rollout at batch 16, gradients of input and weight
    layer = nn.Linear(1072, 1024)
    x = torch.randn(16, 1072, requires_grad=True)

    def f():
        layer.zero_grad()
        x.grad = None
        (layer(x) ** 2).mean().backward()
    return f


if __name__ == "__main__":
    print(f"# PyTorch {torch.__version__} CPU, {torch.get_num_threads()} threads")
    bench("mlp4x512_b256_fwd_bwd_adam", 5, 30, mlp_step())
    bench("temporal_block_b64_64to128_L50", 3, 20, temporal_step())
    bench("map_encoder_b64_64px_fwd_bwd", 3, 20, map_encoder_step())
    bench("linear_b16_1072to1024_fwd_bwd", 5, 50, linear_b16_step())
    bench("rollout90_b1_fwd_bwd", 1, 5, rollout(1))
    bench("rollout90_b16_fwd_bwd", 1, 5, rollout(16))
