"""PyTorch twin of motionkit's HuMoR CVAE (`small` preset) for the speed ratio: the same
networks (GroupNorm MLPs, 48-d latent, z fed to every decoder layer), the same per-step work
(canonical frame, posterior and prior, decode, residual composition with Rodrigues, body-model
forward kinematics of the 31-bone cmu_mb tree for the joint and consistency losses, contact BCE
and velocity) over a 10-step autoregressive window at batch 32, forward and backward; and a
90-step sampling rollout (prior, decode, re-orthonormalize, back to the world) at batch 1 and 50.

Usage: python humor_cvae.py [filter]   (prints `bench NAME median_ms=...`)
"""
import json
import os
import torch
import torch.nn as nn
from harness import bench

torch.manual_seed(0)
torch.set_num_threads(int(os.environ.get("THREADS", "2")))
STATE, LAT, HID, S, W = 339, 48, 256, 16, 10
meta = json.load(open(os.path.join(os.path.dirname(__file__), "../../models/body/body.json")))
PARENTS = meta["bone_parents"]
NB = len(PARENTS)
SMPL = meta["smpl22_bones"]
depth = [0] * NB
for c in range(1, NB):
    depth[c] = depth[PARENTS[c]] + 1
LEVELS = [[c for c in range(NB) if depth[c] == d] for d in range(max(depth) + 1)]
ORDER = [c for l in LEVELS for c in l]
INV = [0] * NB
for pos, b in enumerate(ORDER):
    INV[b] = pos
EXPAND = [SMPL.index(b) if b in SMPL else 22 for b in range(NB)]
MEAN_HEADS = torch.randn(1, NB * 3) * 0.3
HEAD_BASIS = torch.randn(S, NB * 3) * 0.01


class Mlp(nn.Module):
    def __init__(self, widths, skip=0):
        super().__init__()
        self.lin = nn.ModuleList(nn.Linear(widths[i] + (skip if i else 0), widths[i + 1]) for i in range(len(widths) - 1))
        self.norm = nn.ModuleList(nn.GroupNorm(16, w) for w in widths[1:-1])
        self.skip = skip

    def forward(self, x, z=None):
        h = self.lin[0](x)
        for i in range(1, len(self.lin)):
            h = torch.relu(self.norm[i - 1](h))
            if z is not None:
                h = torch.cat([h, z], 1)
            h = self.lin[i](h)
        return h


prior = Mlp([STATE, HID, HID, 2 * LAT])
post = Mlp([2 * STATE, HID, HID, 2 * LAT])
dec = Mlp([STATE + LAT, HID, HID, 216], skip=LAT)
params = list(prior.parameters()) + list(post.parameters()) + list(dec.parameters())


def rodrigues(r):
    t2 = (r * r).sum(1, keepdim=True)
    small = t2 < 1e-8
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    a = torch.where(small, 1 - t2 / 6, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(t)) / t2s)
    x, y, z = r[:, 0:1], r[:, 1:2], r[:, 2:3]
    o = torch.zeros_like(x)
    K = torch.cat([o, -z, y, z, o, -x, -y, x, o], 1).view(-1, 3, 3)
    rr = r.unsqueeze(2) @ r.unsqueeze(1)
    eye = torch.eye(3).unsqueeze(0)
    return eye * (1 - b * t2).view(-1, 1, 1) + rr * b.view(-1, 1, 1) + K * a.view(-1, 1, 1)


def frame(x):
    x = x.detach()
    n = x.shape[0]
    R = x[:, 6:15].view(n, 3, 3)
    hx = -R[:, 0, 1] + R[:, 1, 0]
    hy = -R[:, 1, 1] - R[:, 0, 0]
    l = (hx * hx + hy * hy).sqrt().clamp(min=1e-9)
    ux, uy = hx / l, hy / l
    o, one = torch.zeros_like(ux), torch.ones_like(ux)
    A = torch.stack([-uy, ux, o, -ux, -uy, o, o, o, one], 1).view(n, 3, 3)
    org = torch.stack([x[:, 0], x[:, 1], o], 1).view(n, 1, 3)
    return A, org


def transform(x, A, org, inverse):
    n = x.shape[0]
    def pts(p, k, shift):
        p = p.view(n, k, 3)
        if inverse:
            v = p @ A
            return (v + org if shift else v).view(n, -1)
        p = p - org if shift else p
        return (p @ A.transpose(1, 2)).view(n, -1)
    Aroot = A.transpose(1, 2) if inverse else A
    return torch.cat([pts(x[:, 0:3], 1, True), pts(x[:, 3:6], 1, False), (Aroot @ x[:, 6:15].view(n, 3, 3)).view(n, 9),
                      pts(x[:, 15:18], 1, False), x[:, 18:207], pts(x[:, 207:273], 22, True), pts(x[:, 273:339], 22, False)], 1)


def decode(xp, z):
    out = dec(torch.cat([xp, z], 1), z)
    n = xp.shape[0]
    rot = lambda aa, prev, k: (rodrigues(aa.reshape(n * k, 3)) @ prev.reshape(n * k, 3, 3)).view(n, k * 9)
    state = torch.cat([xp[:, 0:3] + out[:, 0:3], xp[:, 3:6] + out[:, 3:6], rot(out[:, 6:9], xp[:, 6:15], 1), xp[:, 15:18] + out[:, 9:12],
                       rot(out[:, 12:75], xp[:, 18:207], 21), xp[:, 207:273] + out[:, 75:141], xp[:, 273:339] + out[:, 141:207]], 1)
    return state, out[:, 207:216]


def fk_joints(x, betas):
    n = x.shape[0]
    rot22 = torch.cat([x[:, 6:15].view(n, 1, 3, 3), x[:, 18:207].view(n, 21, 3, 3)], 1)
    D = torch.cat([rot22, torch.eye(3).expand(n, 1, 3, 3)], 1)[:, EXPAND]
    H = (betas @ HEAD_BASIS + MEAN_HEADS).view(n, NB, 3)
    G, X = D[:, 0:1], x[:, 0:3].view(n, 1, 3)
    for lvl in LEVELS[1:]:
        par = [INV[PARENTS[c]] for c in lvl]
        gp, xp = G[:, par], X[:, par]
        off = H[:, lvl] - H[:, [PARENTS[c] for c in lvl]]
        G = torch.cat([G, gp @ D[:, lvl]], 1)
        X = torch.cat([X, xp + (gp @ off.unsqueeze(-1)).squeeze(-1)], 1)
    return X[:, INV][:, SMPL].reshape(n, 66)


def mse(a, b):
    return ((a - b) ** 2).mean()


def window_loss(states, contacts, betas):
    x_in = states[0]
    total = 0
    parts = [(0, 3), (3, 3), (6, 9), (15, 3), (18, 189), (207, 66), (273, 66)]
    for k in range(W):
        A, org = frame(x_in)
        prev, nxt = transform(x_in, A, org, False), transform(states[k + 1], A, org, False)
        qm, ql = post(torch.cat([prev, nxt], 1)).chunk(2, 1)
        pm, pl = prior(prev).chunk(2, 1)
        z = qm + (0.5 * ql).exp() * torch.randn_like(qm)
        st, logits = decode(prev, z)
        recon = sum(mse(st[:, a:a + l], nxt[:, a:a + l]) for a, l in parts)
        kl = (0.5 * (pl - ql + (ql.exp() + (qm - pm) ** 2) / pl.exp() - 1)).sum(1).mean()
        j = fk_joints(st, betas)
        body = mse(j, nxt[:, 207:273]) + mse(j, st[:, 207:273])
        bce = nn.functional.binary_cross_entropy_with_logits(logits, contacts[k + 1])
        vel = st[:, 273:339].view(-1, 22, 3)[:, [0, 4, 5, 7, 8, 10, 11, 20, 21]]
        cv = (torch.sigmoid(logits) * (vel ** 2).sum(2)).mean()
        total = total + recon + 4e-4 * kl + body + 0.01 * bce + 0.01 * cv
        x_in = transform(st, A, org, True).detach()
    return total / W


def random_states(n):
    x = torch.randn(n, STATE) * 0.1
    eye = torch.eye(3).reshape(9)
    x[:, 6:15] = eye
    x[:, 18:207] = eye.repeat(21)
    x[:, 2] += 0.9
    return x


B = 32
states = [random_states(B) for _ in range(W + 1)]
contacts = [torch.rand(B, 9).round() for _ in range(W + 1)]
betas = torch.randn(B, S) * 0.5


def train_step():
    for p in params:
        p.grad = None
    window_loss(states, contacts, betas).backward()


def orthonormalize(m):
    a1, a2 = m[:, :, 0], m[:, :, 1]
    b1 = a1 / a1.norm(dim=1, keepdim=True).clamp(min=1e-12)
    u = a2 - b1 * (b1 * a2).sum(1, keepdim=True)
    b2 = u / u.norm(dim=1, keepdim=True).clamp(min=1e-12)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=1)], 2)


def rollout(n, steps=90):
    with torch.no_grad():
        x = random_states(n)
        for _ in range(steps):
            A, org = frame(x)
            c = transform(x, A, org, False)
            pm, pl = prior(c).chunk(2, 1)
            st, logits = decode(c, pm + (0.5 * pl).exp() * torch.randn_like(pm))
            root = orthonormalize(st[:, 6:15].view(n, 3, 3)).view(n, 9)
            pose = orthonormalize(st[:, 18:207].reshape(n * 21, 3, 3)).view(n, 189)
            st = torch.cat([st[:, 0:6], root, st[:, 15:18], pose, st[:, 207:]], 1)
            x = transform(st, A, org, True)
            torch.sigmoid(logits)
        return x.sum().item()


bench("humor_train_b32_w10_fwd_bwd", 1, 5, train_step, width=34)
bench("humor_rollout_90_b1", 1, 5, lambda: rollout(1), width=34)
bench("humor_rollout_90_b50", 1, 5, lambda: rollout(50), width=34)
