"""PyTorch twin of motionkit's TRACE `small` denoiser (crates/trace/src/model.rs), for the kernel
ratio printed by `motionkit trace bench` / bench/compare_trace.sh.

Same layer sizes: history MLPs 248->128->64->64 (LayerNorm, ReLU) for ego and neighbours (12,
max-pooled), map CNN 1->16->32 (3x3 stride 2, GroupNorm, ReLU) -> 1x1 to 32 features queried
bilinearly along the rolled-out noisy trajectory, time MLP 32->128->32 (Mish), temporal U-Net
38 -> 32/64/128 with two residual blocks per level (Conv1d k5 + GroupNorm(8) + Mish, additive
conditioning), down by Conv1d(k3, s2), up by ConvTranspose1d(k4, s2, p1), unicycle rollout by
cumulative sums. Measures (1) a guided denoising step: forward + backward to the input (no
weight gradients) at batch 400; (2) a training step: loss forward + backward + Adam at batch 64.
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
H, T, K, CROP = 31, 52, 12, 64


def mlp(ws, norm=True):
    layers = []
    for i in range(len(ws) - 1):
        layers.append(nn.Linear(ws[i], ws[i + 1]))
        if i < len(ws) - 2:
            if norm:
                layers.append(nn.LayerNorm(ws[i + 1]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Res(nn.Module):
    def __init__(self, a, b, c):
        super().__init__()
        self.c1, self.n1 = nn.Conv1d(a, b, 5, padding=2), nn.GroupNorm(8, b)
        self.c2, self.n2 = nn.Conv1d(b, b, 5, padding=2), nn.GroupNorm(8, b)
        self.cond = nn.Linear(c, b)
        self.res = nn.Conv1d(a, b, 1) if a != b else nn.Identity()

    def forward(self, x, c):
        h = F.mish(self.n1(self.c1(x))) + self.cond(F.mish(c))[:, :, None]
        return F.mish(self.n2(self.c2(h))) + self.res(x)


class Trace(nn.Module):
    def __init__(self, dims=(32, 64, 128), feat=32):
        super().__init__()
        self.ego, self.nb = mlp([H * 8, 128, 64, 64]), mlp([H * 8, 128, 64, 64])
        self.map = nn.Sequential(nn.Conv2d(1, 16, 3, 2, 1), nn.GroupNorm(8, 16), nn.ReLU(),
                                 nn.Conv2d(16, 32, 3, 2, 1), nn.GroupNorm(8, 32), nn.ReLU(), nn.Conv2d(32, feat, 1))
        self.time = nn.Sequential(nn.Linear(32, 128), nn.Mish(), nn.Linear(128, 32))
        cd = 32 + 128
        d = [6 + feat, *dims]
        pairs = list(zip(d[:-1], d[1:]))
        self.downs = nn.ModuleList([nn.ModuleList([Res(a, b, cd), Res(b, b, cd),
                                    nn.Conv1d(b, b, 3, 2, 1) if i + 1 < len(pairs) else nn.Identity()]) for i, (a, b) in enumerate(pairs)])
        self.mid = nn.ModuleList([Res(d[-1], d[-1], cd), Res(d[-1], d[-1], cd)])
        self.ups = nn.ModuleList([nn.ModuleList([Res(2 * b, a, cd), Res(a, a, cd),
                                  nn.ConvTranspose1d(a, a, 4, 2, 1) if i + 1 < len(pairs) else nn.Identity()])
                                  for i, (a, b) in enumerate(reversed(pairs[1:]))])
        self.fc, self.fn, self.out = nn.Conv1d(d[1], d[1], 5, padding=2), nn.GroupNorm(8, d[1]), nn.Conv1d(d[1], 2, 1)

    def context(self, ego, nb, mask, mp):
        b = ego.shape[0]
        n = self.nb(nb).view(b, K, -1) * mask[..., None] + (mask[..., None] - 1) * 1e4
        return torch.cat([self.ego(ego), n.max(1).values * mask.max(1, keepdim=True).values], 1), self.map(mp)

    def forward(self, x, k, feat, grid, cur):
        acc, yr = x[..., :1], x[..., 1:]
        v = (cur[:, None, 2:3] + torch.cumsum(acc * 0.1, 1)).clamp(0, 40)
        yaw = cur[:, None, 3:4] + torch.cumsum(yr * 0.1, 1)
        px = torch.cumsum(v * torch.cos(yaw) * 0.1, 1)
        py = torch.cumsum(v * torch.sin(yaw) * 0.1, 1)
        pos = torch.cat([px / 9.6, -py / 9.6], 2)[:, :, None, :]
        g = F.grid_sample(grid, pos, align_corners=False)[..., 0]
        inp = torch.cat([torch.cat([px, py, v, yaw], 2).transpose(1, 2), x.transpose(1, 2), g], 1)
        half = 16
        e = torch.exp(-torch.arange(half) * (torch.log(torch.tensor(10000.0)) / (half - 1)))
        temb = self.time(torch.cat([torch.sin(k[:, None] * e), torch.cos(k[:, None] * e)], 1))
        c = torch.cat([temb, feat], 1)
        h, skips = inp, []
        for r1, r2, dn in self.downs:
            h = r2(r1(h, c), c)
            skips.append(h)
            h = dn(h)
        h = self.mid[1](self.mid[0](h, c), c)
        for r1, r2, up in self.ups:
            h = r2(r1(torch.cat([h, skips.pop()], 1), c), c)
            h = up(h)
        return self.out(F.mish(self.fn(self.fc(h)))).transpose(1, 2)


def inputs(b):
    return (torch.randn(b, H * 8), torch.randn(b * K, H * 8), torch.ones(b, K), torch.rand(b, 1, CROP, CROP),
            torch.cat([torch.zeros(b, 2), torch.rand(b, 1) + 0.5, torch.zeros(b, 1)], 1))


if __name__ == "__main__":
    m = Trace()
    print(f"# PyTorch {torch.__version__} CPU, {torch.get_num_threads()} threads, TRACE small twin "
          f"({sum(p.numel() for p in m.parameters())} parameters)")
    ego, nb, mask, mp, cur = inputs(400)
    with torch.no_grad():
        feat, grid = m.context(ego, nb, mask, mp)

    def guided():
        # the gradient of the input only, as guidance needs and motionkit computes (its sampler's
        # model is frozen): autograd.grad skips the weights' gradients
        x = torch.randn(400, T, 2, requires_grad=True)
        y = m(x, torch.full((400,), 50.0), feat, grid, cur)
        torch.autograd.grad((y ** 2).sum(), x)
    bench("denoiser fwd+bwd to input, batch 400", 2, 5, guided, width=44)

    opt = torch.optim.Adam(m.parameters(), lr=2e-4)
    ego, nb, mask, mp, cur = inputs(64)

    def train():
        opt.zero_grad()
        f, g = m.context(ego, nb, mask, mp)
        x0 = torch.randn(64, T, 2)
        y = m(x0 + torch.randn_like(x0), torch.randint(0, 100, (64,)).float(), f, g, cur)
        ((y - x0) ** 2).mean().backward()
        opt.step()
    bench("training step fwd+bwd+Adam, batch 64", 2, 10, train, width=44)
