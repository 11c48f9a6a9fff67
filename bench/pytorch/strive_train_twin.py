"""PyTorch twin of motionkit's STRIVE traffic model, trained on the same inputs.

It rules out a bug in motionkit's training (issue 17, part 1): the same architecture as
`crates/strive/src/model.rs` (`small` config), the same losses and optimizer settings as
`crates/strive/src/train.rs`, trained on the tensors `motionkit strive export` writes from the
same dataset. Only what cannot be shared differs: PyTorch's initialization and random stream
(batch draws, input noise, posterior samples). The collision penalties are left out on both
sides (train motionkit with `--vehicle-weight 0 --env-weight 0`): the environment penalty needs
the road rasters and is not a model part.

Every VAL_EVERY steps it prints and writes a CSV row on the validation tensors:
val_recon (posterior sample, as motionkit's loss.csv), val_kl, and the decoded errors in metres
of motionkit's Table 4.5: posterior-mean ADE and minADE / minFDE over K prior samples.

Usage:
  motionkit strive export --data D --split train --out train.npz
  motionkit strive export --data D --split val --scenes 64 --out val.npz
  python strive_train_twin.py train.npz val.npz out.csv [--steps 3000] [--recon mean|sum]
"""
import argparse
import math
import time

import numpy as np
import torch
import torch.nn as nn

from strive_model import Inet, mlp, relative  # the layers the speed twin shares

FEAT, HID, LAT, GRU = 64, 128, 32, 64
POS, SPEED, ACC, STEER, K_MAX, S_MAX = 15.0, 10.0, 4.0, 2.0, 2 * math.pi, 50.0


class Model(nn.Module):
    def __init__(self, past_feat, fut_feat, crop):
        super().__init__()
        self.past = mlp(past_feat, FEAT)
        self.fut = mlp(fut_feat, FEAT)
        convs, c = [], 3
        for o in [16, 32, 64, 64]:
            convs += [nn.Conv2d(c, o, 3, 2, 1), nn.GroupNorm(1, o), nn.ReLU()]
            c = o
        convs.append(nn.Conv2d(c, 16, 1))
        self.cnn = nn.Sequential(*convs)
        cells = crop >> 4
        self.map_head = nn.Linear(16 * cells * cells, FEAT)
        ctx = 2 * FEAT + 2
        self.prior = Inet(ctx, 2 * LAT)
        self.post = Inet(ctx + FEAT, 2 * LAT)
        self.dec = Inet(ctx + LAT + 2 + GRU, HID)
        self.head = nn.Linear(HID, 2)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.gru = nn.GRUCell(4, GRU)

    def context(self, d):
        b, n = d["valid"].shape
        m = self.map_head(self.cnn(d["crops"].flatten(0, 1)).flatten(1)).view(b, n, FEAT)
        return torch.cat([self.past(d["past_feat"]), m, d["class"]], 2)

    def gaussians(self, ctx, d):
        x, y, h, s, _ = d["init"].unbind(2)
        rel0 = relative(x, y, h, s)
        p = self.prior(ctx, rel0, d["adj"])
        q = self.post(torch.cat([ctx, self.fut(d["fut_feat"])], 2), rel0, d["adj"])
        return (p[..., :LAT], p[..., LAT:]), (q[..., :LAT], q[..., LAT:])

    def decode(self, ctx, z, d, dt):
        b, n = d["valid"].shape
        x, y, h, s, k = d["init"].unbind(2)
        length = d["length"]
        g = torch.zeros(b * n, GRU)
        out = []
        for _ in range(d["future"].shape[2]):
            rel = relative(x, y, h, s)
            node = torch.cat([ctx, z, torch.stack([s / SPEED, k / K_MAX], 2), g.view(b, n, GRU)], 2)
            c = self.head(self.dec(node, rel, d["adj"]))
            a, u = c[..., 0] * ACC, c[..., 1] * STEER
            k = (k + u * dt).clamp(-K_MAX, K_MAX)
            h = h + s * k / length * dt
            raw = s + a * dt
            s = raw + (raw.clamp(0, S_MAX) - raw).detach()
            x = x + s * h.cos() * dt
            y = y + s * h.sin() * dt
            gin = torch.cat([c, torch.stack([s / SPEED, k / K_MAX], 2)], 2).view(b * n, 4)
            g = self.gru(gin, g)
            out.append(torch.stack([x, y, h.cos(), h.sin()], 2))
        return torch.stack(out, 2)  # [B, N, T, 4]


def masked_mean(v, valid):
    return (v * valid).sum() / valid.sum().clamp(min=1)


def kl(q, p):
    (qm, qlv), (pm, plv) = q, p
    return 0.5 * ((qlv - plv).exp() + (qm - pm) ** 2 / plv.exp() - 1 - (qlv - plv)).sum(2)


def recon(pred, d, reduce):
    scale = torch.tensor([1 / POS, 1 / POS, 1.0, 1.0])
    per = 0.5 * (((pred - d["future"]) * scale) ** 2).sum((2, 3))
    return masked_mean(per / pred.shape[2] if reduce == "mean" else per, d["valid"])


def load(path):
    z = np.load(path)
    d = {k: torch.from_numpy(z[k].astype(np.float32)) for k in z.files if k != "crops"}
    d["crops"] = torch.from_numpy(z["crops"])  # u8, scaled per batch
    return d, float(z["dt"][0])


def select(data, idx, noise=0.0):
    d = {k: v[idx] for k, v in data.items() if k != "dt"}
    d["crops"] = d["crops"].float() / 255.0
    valid = d["valid"]
    n = valid.shape[1]
    d["adj"] = valid.unsqueeze(2) * valid.unsqueeze(1) * (1 - torch.eye(n))
    if noise > 0:
        d["past_feat"] = d["past_feat"] + torch.randn_like(d["past_feat"]) * noise
    return d


@torch.no_grad()
def validate(model, val, dt, reduce, samples=10):
    rows = {"val_recon": 0.0, "val_kl": 0.0, "post_ade": 0.0, "min_ade": 0.0, "min_fde": 0.0}
    chunks = [torch.arange(i, min(i + 8, len(val["valid"]))) for i in range(0, len(val["valid"]), 8)]
    agents = 0.0
    for idx in chunks:
        d = select(val, idx)
        ctx = model.context(d)
        p, q = model.gaussians(ctx, d)
        zq = q[0] + (0.5 * q[1]).exp() * torch.randn_like(q[0])
        rows["val_recon"] += recon(model.decode(ctx, zq, d, dt), d, reduce).item() / len(chunks)
        rows["val_kl"] += masked_mean(kl(q, p), d["valid"]).item() / len(chunks)
        err = lambda pred: (pred[..., :2] - d["future"][..., :2]).norm(dim=3)  # [B, N, T]
        v = d["valid"]
        rows["post_ade"] += (err(model.decode(ctx, q[0], d, dt)).mean(2) * v).sum().item()
        ades, fdes = [], []
        for _ in range(samples):
            e = err(model.decode(ctx, p[0] + (0.5 * p[1]).exp() * torch.randn_like(p[0]), d, dt))
            ades.append(e.mean(2))
            fdes.append(e[..., -1])
        rows["min_ade"] += (torch.stack(ades).amin(0) * v).sum().item()
        rows["min_fde"] += (torch.stack(fdes).amin(0) * v).sum().item()
        agents += v.sum().item()
    for k in ("post_ade", "min_ade", "min_fde"):
        rows[k] /= agents
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("train")
    ap.add_argument("val")
    ap.add_argument("csv")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--kl-weight", type=float, default=0.004)
    ap.add_argument("--kl-anneal", type=int, default=2000)
    ap.add_argument("--recon", choices=["mean", "sum"], default="mean")
    ap.add_argument("--val-every", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    train, dt = load(a.train)
    val, _ = load(a.val)
    model = Model(train["past_feat"].shape[2], train["fut_feat"].shape[2], train["crops"].shape[-1])
    print(f"# parameters {sum(p.numel() for p in model.parameters())}", flush=True)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    scenes = len(train["valid"])
    start = time.time()
    with open(a.csv, "w") as f:
        f.write("step,train_loss,val_recon,val_kl,post_ade,min_ade,min_fde,seconds\n")
        for step in range(1, a.steps + 1):
            d = select(train, torch.randint(0, scenes, (a.batch,)), noise=0.01)
            ctx = model.context(d)
            p, q = model.gaussians(ctx, d)
            zq = q[0] + (0.5 * q[1]).exp() * torch.randn_like(q[0])
            r = recon(model.decode(ctx, zq, d, dt), d, a.recon)
            anneal = min(1.0, step / a.kl_anneal) if a.kl_anneal > 0 else 1.0
            loss = r + a.kl_weight * anneal * masked_mean(kl(q, p), d["valid"])
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            opt.step()
            if step % a.val_every == 0 or step == a.steps:
                model.eval()
                v = validate(model, val, dt, a.recon)
                model.train()
                row = [step, loss.item(), v["val_recon"], v["val_kl"], v["post_ade"], v["min_ade"],
                       v["min_fde"], time.time() - start]
                f.write(",".join(f"{x:.6g}" for x in row) + "\n")
                f.flush()
                print(" ".join(f"{k}={x:.4g}" for k, x in zip(
                    ["step", "loss", "recon", "kl", "postADE", "minADE", "minFDE", "s"], row)), flush=True)


if __name__ == "__main__":
    main()
