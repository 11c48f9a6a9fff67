"""PyTorch twin of motionkit's STRIVE traffic model (the `small` config) for the kernel ratio:
one training-style forward and backward pass (context, posterior interaction net,
12-step autoregressive decoder with message passing, GRU and kinematic bicycle model,
reconstruction loss) on 8 scenes of 12 vehicles, on the CPU.

Usage: python strive_model.py [filter]   (prints `bench NAME median_ms=...`)

Two rows: `strive_model_b8_fwd_bwd` with the edge MLPs on the concatenated pair features, as
the reference computes them, and `..._split` with their first layer computed in parts, as
motionkit computes it (the same function).
"""
import math
import torch
import torch.nn as nn
from harness import bench

torch.manual_seed(0)
B, N, T, P = 8, 12, 12, 4
FEAT, HID, LAT, GRU, CROP = 64, 128, 32, 64, 64
PAST, FUT, REL = P * 5 + 1 + 4, T * 5, 6


def mlp(i, o, layers=3):
    mods, w = [], i
    for _ in range(layers - 1):
        mods += [nn.Linear(w, HID), nn.LayerNorm(HID), nn.ReLU()]
        w = HID
    mods.append(nn.Linear(w, o))
    return nn.Sequential(*mods)


class Inet(nn.Module):
    def __init__(self, node, out):
        super().__init__()
        self.edge = mlp(2 * node + REL, HID)
        self.update = mlp(node + HID, out)

    # True: the first edge layer in parts, h_i W_i + h_j W_j + rel W_rel + b, as motionkit
    # computes it (crates/strive/src/model.rs); False: on the concatenated pairs, as the
    # reference does.
    split = False

    def forward(self, h, rel, adj):
        b, n, d = h.shape
        if Inet.split:
            first, w = self.edge[0], self.edge[0].weight
            pre = (rel @ w[:, 2 * d:].T + first.bias + (h @ w[:, :d].T).unsqueeze(2)
                   + (h @ w[:, d:2 * d].T).unsqueeze(1))
            e = self.edge[1:](pre)
        else:
            hi = h.unsqueeze(2).expand(b, n, n, d)
            hj = h.unsqueeze(1).expand(b, n, n, d)
            e = self.edge(torch.cat([hi, hj, rel], 3))
        e = (e + (adj.unsqueeze(3) - 1) * 1e4).amax(2) * adj.sum(2, keepdim=True).clamp(max=1)
        return self.update(torch.cat([h, e], 2))


def relative(x, y, h, s):
    dx = x.unsqueeze(1) - x.unsqueeze(2)
    dy = y.unsqueeze(1) - y.unsqueeze(2)
    c, sn = h.unsqueeze(2).cos(), h.unsqueeze(2).sin()
    dh = h.unsqueeze(1) - h.unsqueeze(2)
    n = x.shape[1]
    return torch.stack([(c * dx + sn * dy) / 15, (c * dy - sn * dx) / 15, dh.cos(), dh.sin(),
                        s.unsqueeze(1).expand(-1, n, n) / 10, s.unsqueeze(2).expand(-1, n, n) / 10], 3)


class Model(nn.Module):
    def __init__(self):
        super().__init__()
        self.past = mlp(PAST, FEAT)
        self.fut = mlp(FUT, FEAT)
        convs, c = [], 3
        for o in [16, 32, 64, 64]:
            convs += [nn.Conv2d(c, o, 3, 2, 1), nn.GroupNorm(1, o), nn.ReLU()]
            c = o
        convs.append(nn.Conv2d(c, 16, 1))
        self.cnn = nn.Sequential(*convs)
        self.map_head = nn.Linear(16 * 4 * 4, FEAT)
        ctx = 2 * FEAT + 2
        self.prior = Inet(ctx, 2 * LAT)
        self.post = Inet(ctx + FEAT, 2 * LAT)
        self.dec = Inet(ctx + LAT + 2 + GRU, HID)
        self.head = nn.Linear(HID, 2)
        self.gru = nn.GRUCell(4, GRU)

    def forward(self, past, fut, crops, cls, init, length, adj, target, eps):
        ctx = torch.cat([self.past(past), self.map_head(self.cnn(crops).flatten(1)).view(B, N, FEAT), cls], 2)
        x, y, h, s, k = init
        rel0 = relative(x, y, h, s)
        q = self.post(torch.cat([ctx, self.fut(fut)], 2), rel0, adj)
        p = self.prior(ctx, rel0, adj)
        mu, lv = q[..., :LAT], q[..., LAT:]
        z = mu + (0.5 * lv).exp() * eps
        g = torch.zeros(B * N, GRU)
        out = []
        for _ in range(T):
            rel = relative(x, y, h, s)
            node = torch.cat([ctx, z, torch.stack([s / 10, k / (2 * math.pi)], 2), g.view(B, N, GRU)], 2)
            c = self.head(self.dec(node, rel, adj))
            a, u = c[..., 0] * 4, c[..., 1] * 2
            k = (k + u * 0.5).clamp(-2 * math.pi, 2 * math.pi)
            h = h + s * k / length * 0.5
            raw = s + a * 0.5
            s = raw + (raw.clamp(0, 50) - raw).detach()
            x = x + s * h.cos() * 0.5
            y = y + s * h.sin() * 0.5
            g = self.gru(torch.cat([c.view(B * N, 2), torch.stack([s / 10, k / (2 * math.pi)], 2).view(B * N, 2)], 1), g)
            out.append(torch.stack([x, y, h.cos(), h.sin()], 2))
        pred = torch.stack(out, 2)
        recon = ((pred - target) ** 2).sum((2, 3)).mean()
        kl = 0.5 * ((lv - p[..., LAT:]).exp() + (mu - p[..., :LAT]) ** 2 / p[..., LAT:].exp() - 1 - (lv - p[..., LAT:])).sum(2).mean()
        return recon + 0.004 * kl


def main():
    torch.set_num_threads(int(__import__("os").environ.get("THREADS", "2")))
    m = Model()
    past = torch.randn(B, N, PAST) * 0.3
    fut = torch.randn(B, N, FUT) * 0.3
    crops = (torch.rand(B * N, 3, CROP, CROP) > 0.5).float()
    cls = torch.zeros(B, N, 2)
    cls[..., 0] = 1
    init = [torch.randn(B, N) * 10, torch.randn(B, N) * 10, torch.randn(B, N), torch.rand(B, N) * 10, torch.zeros(B, N)]
    length = torch.full((B, N), 4.5)
    adj = 1 - torch.eye(N).expand(B, N, N)
    target = torch.randn(B, N, T, 4)
    eps = torch.randn(B, N, LAT)
    print(f"# parameters {sum(p.numel() for p in m.parameters())}")

    def step():
        m.zero_grad()
        m(past, fut, crops, cls, init, length, adj, target, eps).backward()

    bench("strive_model_b8_fwd_bwd", 2, 10, step)
    Inet.split = True
    bench("strive_model_b8_fwd_bwd_split", 2, 10, step)


if __name__ == "__main__":
    main()
