"""PyTorch twin of `motionkit caspr bench`'s TPointNet++ row (crates/caspr/src/tpointnet.rs and
pointnet2.rs, the `small` preset, full TPointNet++ variant): a forward and backward pass over
one sequence of 5 frames x 1024 points.

- Local branch: PointNet++ with three multi-scale set-abstraction levels (256, 64, 16 centres;
  radii 0.05/0.1, 0.1/0.2, 0.2/0.4; 16 samples; widths [32,32]+[32,64], [64,64]+[64,128],
  [128,128]+[128,256]), feature propagation [128,128], [128,128], [64,64], a GroupNorm head and
  a 64-wide output, on the 6 quadratic features (x^2, y^2, z^2, xz, xy, zy).
- Global branch: the space-time PointNet on (x, y, z, t), widths [32, 64, 128] with GroupNorm,
  max-pooled over all points of the sequence.
- Shared head: 224 -> 224 -> 256 with GroupNorm(16), T-NOCS (4 wide, sigmoid), z0 by max-pool.

The host geometry (farthest point sampling, ball query, three nearest) is written with torch ops
over all frames at once, as a CPU PyTorch user without the CUDA extensions runs it, and is
timed inside the forward pass as motionkit times its own.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
from harness import bench  # noqa: E402

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(int(os.environ.get("THREADS", os.environ.get("MOTIONKIT_THREADS", os.cpu_count()))))
torch.manual_seed(0)

FRAMES, POINTS, GROUPS = 5, 1024, 16
LEVELS = [
    (256, [(0.05, 16, [32, 32]), (0.1, 16, [32, 64])]),
    (64, [(0.1, 16, [64, 64]), (0.2, 16, [64, 128])]),
    (16, [(0.2, 16, [128, 128]), (0.4, 16, [128, 256])]),
]
PROPAGATION = [[128, 128], [128, 128], [64, 64]]
LOCAL_OUT, GLOBAL, LATENT = 64, [32, 64, 128], 256


def fps(xyz, count):
    """[F, N, 3] -> [F, count] indices; starts at point 0 like motionkit."""
    f, n, _ = xyz.shape
    chosen = torch.zeros(f, count, dtype=torch.long)
    dist = torch.full((f, n), float("inf"))
    rows = torch.arange(f)
    for i in range(1, count):
        last = xyz[rows, chosen[:, i - 1]].unsqueeze(1)
        dist = torch.minimum(dist, ((xyz - last) ** 2).sum(2))
        chosen[:, i] = torch.argmax(dist, 1)
    return chosen


def ball_query(xyz, centres, radius, k):
    """The first k points in index order within radius, padded with the first found."""
    n = xyz.shape[1]
    inside = torch.cdist(centres, xyz) ** 2 <= radius * radius
    order = torch.where(inside, torch.arange(n), torch.full_like(inside, n, dtype=torch.long))
    idx = torch.topk(order, k, dim=2, largest=False).values.sort(2).values
    return torch.where(idx == n, idx[..., :1], idx)


def gather(x, idx):
    """x [F, N, C], idx [F, ...] -> [F, ..., C]."""
    f = x.shape[0]
    flat = idx.reshape(f, -1)
    out = torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[2]))
    return out.reshape(*idx.shape, x.shape[2])


def group_norm(norm, x):
    """GroupNorm over [B, P, C] with statistics over all P points."""
    return norm(x.transpose(1, 2)).transpose(1, 2)


def chain(i, widths):
    layers = []
    for o in widths:
        layers.append(nn.Linear(i, o))
        i = o
    return nn.ModuleList(layers)


def mlp(layers, x):
    for l in layers:
        x = F.relu(l(x))
    return x


class PointNet2(nn.Module):
    def __init__(self, features):
        super().__init__()
        widths = [features]
        self.abstraction = nn.ModuleList()
        for _, scales in LEVELS:
            self.abstraction.append(nn.ModuleList(chain(widths[-1] + 3, w) for _, _, w in scales))
            widths.append(sum(w[-1] for _, _, w in scales))
        self.propagation = nn.ModuleList()
        coarse = widths[-1]
        for k, w in enumerate(PROPAGATION):
            self.propagation.append(chain(coarse + widths[len(LEVELS) - 1 - k], w))
            coarse = w[-1]
        self.head = nn.Linear(coarse, coarse)
        self.head_norm = nn.GroupNorm(GROUPS, coarse)
        self.out = nn.Linear(coarse, LOCAL_OUT)

    def forward(self, xyz, feats):
        xyzs, levels = [xyz], [feats]
        for (count, scales), layers in zip(LEVELS, self.abstraction):
            prev_xyz, prev = xyzs[-1], levels[-1]
            centres = torch.gather(prev_xyz, 1, fps(prev_xyz, count).unsqueeze(-1).expand(-1, -1, 3))
            outs = []
            for (radius, k, _), scale in zip(scales, layers):
                idx = ball_query(prev_xyz, centres, radius, k)
                rel = gather(prev_xyz, idx) - centres.unsqueeze(2)
                x = mlp(scale, torch.cat([rel, gather(prev, idx)], 3))
                outs.append(x.max(2).values)
            xyzs.append(centres)
            levels.append(torch.cat(outs, 2))
        coarse = levels.pop()
        for k, layers in enumerate(self.propagation):
            level = len(LEVELS) - 1 - k
            fine, fine_xyz, coarse_xyz = levels.pop(), xyzs[level], xyzs[level + 1]
            d, idx = torch.topk(torch.cdist(fine_xyz, coarse_xyz), 3, dim=2, largest=False)
            w = 1.0 / (d + 1e-8)
            w = w / w.sum(2, keepdim=True)
            interpolated = (gather(coarse, idx) * w.unsqueeze(-1)).sum(2)
            coarse = mlp(layers, torch.cat([fine, interpolated], 2))
        return self.out(F.relu(group_norm(self.head_norm, self.head(coarse))))


class TPointNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.local = PointNet2(6)
        self.glob = chain(4, GLOBAL)
        self.glob_norms = nn.ModuleList(nn.GroupNorm(GROUPS, w) for w in GLOBAL)
        head = LOCAL_OUT + GLOBAL[0] + GLOBAL[-1]
        self.head1, self.norm1 = nn.Linear(head, head), nn.GroupNorm(GROUPS, head)
        self.head2, self.norm2 = nn.Linear(head, LATENT), nn.GroupNorm(GROUPS, LATENT)
        self.tnocs = nn.Linear(LATENT, 4)

    def forward(self, xyzt):
        b, p, _ = xyzt.shape
        xyz = xyzt[..., :3].reshape(b * FRAMES, p // FRAMES, 3)
        x, y, z = xyz[..., 0:1], xyz[..., 1:2], xyz[..., 2:3]
        quad = torch.cat([x * x, y * y, z * z, x * z, x * y, z * y], 2)
        local = self.local(xyz, quad).reshape(b, p, LOCAL_OUT)
        h, first = xyzt, None
        for k, (l, norm) in enumerate(zip(self.glob, self.glob_norms)):
            h = group_norm(norm, l(h))
            if k < len(self.glob) - 1:
                h = F.relu(h)
            if k == 0:
                first = h
        pooled = h.max(1, keepdim=True).values.expand(b, p, h.shape[2])
        x = torch.cat([local, pooled, first], 2)
        x = F.relu(group_norm(self.norm1, self.head1(x)))
        features = group_norm(self.norm2, self.head2(x))
        tnocs = torch.sigmoid(self.tnocs(F.relu(features)))
        return features.max(1).values, tnocs


def cloud(n):
    a, b = torch.rand(n) * 2.4 - 1.2, torch.rand(n) * 2.4 - 1.2
    return torch.stack([0.5 * a.sin(), 0.5 * b.sin(), 2.0 - 0.5 * a.cos() * b.cos()], 1)


def main():
    model = TPointNet()
    xyz = torch.stack([cloud(POINTS) for _ in range(FRAMES)])
    t = torch.linspace(0, 5, FRAMES).reshape(FRAMES, 1, 1).expand(FRAMES, POINTS, 1)
    xyzt = torch.cat([xyz, t], 2).reshape(1, FRAMES * POINTS, 4)

    def step():
        model.zero_grad()
        z0, tnocs = model(xyzt)
        loss = tnocs.mean() + z0.mean()
        loss.backward()
        loss.item()

    bench("caspr_tpointnet_fwd_bwd", 1, 5, step)


if __name__ == "__main__":
    main()
