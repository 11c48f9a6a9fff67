"""PyTorch twin of motionkit's TRACE training, on the very batches motionkit trains on.

It rules out a bug in motionkit's TRACE training (issue 17, part 1). `motionkit trace export`
writes a fresh run's stream: every step's samples after classifier-free dropout, the diffusion
step and noise of each sample, the validation batch with the noise of the runner's validation
stream, the config (with the normalization) and motionkit's initial weights. This script builds
the denoiser of `crates/trace/src/model.rs` with motionkit's parameter names and layouts
(Linear weights [in, out], Conv1d weights [kernel * in, out] tap-major, sub-pixel upsampling),
starts from those initial weights and trains with the runner's Adam (burn's defaults), global
norm clipping and EMA. So the two runs differ only by floating-point rounding: their losses
agree step for step at first and then drift apart as rounding differences grow.

Every `val_every` steps it writes a row of `loss.csv` in motionkit's format (step, mean train
loss since the last row, validation loss of the EMA weights on the exported validation batch,
the quantity motionkit's loss.csv has). At the end (and every `val_every` steps) it saves the
EMA weights as a motionkit checkpoint directory (`config.toml` + `model.safetensors`), so that
`motionkit trace eval --ckpt OUT` scores the PyTorch-trained model with motionkit's own Table
5.1 code.

`--check CKPT` only evaluates a motionkit checkpoint on the validation batch and prints its
loss, for the forward's parity with motionkit (compare with the last row of its loss.csv).

Usage:
  motionkit --seed 0 trace export --data D1,D2 --steps 3000 --val-every 50 --out STREAM
  python trace_train_twin.py STREAM OUT [--threads 1]
  python trace_train_twin.py STREAM --check RUN
"""
import argparse
import json
import math
import os
import struct
import sys
import time
import tomllib

import numpy as np
import torch
import torch.nn.functional as F

FORMAT = "motionkit-checkpoint-v1"
HIST_FEATS = 8


def fnv1a(h, data):
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def read_safetensors(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        body = f.read()
    out = {}
    for name, v in header.items():
        if name == "__metadata__":
            continue
        assert v["dtype"] == "F32", f"{path}: {name} is {v['dtype']}, expected F32"
        a, b = v["data_offsets"]
        out[name] = torch.from_numpy(np.frombuffer(body[a:b], dtype="<f4").copy()).view(v["shape"])
    return out


def write_safetensors(path, tensors):
    """motionkit's checkpoint format: sorted names, FNV-1a checksum over names and bytes."""
    names = sorted(tensors)
    blobs = [tensors[n].detach().contiguous().numpy().astype("<f4").tobytes() for n in names]
    h = 0xCBF29CE484222325
    for n, b in zip(names, blobs):
        h = fnv1a(fnv1a(h, n.encode()), b)
    header, at = {}, 0
    for n, b in zip(names, blobs):
        header[n] = {"dtype": "F32", "shape": list(tensors[n].shape), "data_offsets": [at, at + len(b)]}
        at += len(b)
    header["__metadata__"] = {"format": FORMAT, "checksum": f"{h:016x}"}
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(blobs))
    os.replace(tmp, path)


class Twin:
    """The denoiser of crates/trace/src/model.rs over a dict of motionkit-named parameters."""

    def __init__(self, params, cfg):
        self.p = params
        self.cfg = cfg
        f = cfg["features"]
        n = f["normalization"]
        self.smean, self.sstd = torch.tensor(n["state_mean"]), torch.tensor(n["state_std"])
        self.amean, self.astd = torch.tensor(n["action_mean"]), torch.tensor(n["action_std"])
        self.dt, self.lim, self.half = f["dt"], f["limits"], f["crop_px"] * f["crop_res"] / 2
        self.levels = len(cfg["denoiser"]["unet_widths"])

    def linear(self, name, x):
        return x @ self.p[name + ".weight"] + self.p[name + ".bias"]

    def mlp(self, name, x, act, norms):
        i = 0
        h = self.linear(f"{name}.layers.0", x)
        while f"{name}.layers.{i + 1}.weight" in self.p:
            if norms:
                h = F.layer_norm(h, h.shape[-1:], self.p[f"{name}.norms.{i}.Layer.gamma"],
                                 self.p[f"{name}.norms.{i}.Layer.beta"], 1e-5)
            h = act(h)
            i += 1
            h = self.linear(f"{name}.layers.{i}", h)
        return h

    def conv1d(self, name, x, stride=1):
        w = self.p[name + ".weight"]
        cin = x.shape[1]
        k = w.shape[0] // cin
        w = w.view(k, cin, -1).permute(2, 1, 0)
        return F.conv1d(x, w, self.p[name + ".bias"], stride, k // 2)

    def gn(self, name, x, groups=8):
        return F.group_norm(x, groups, self.p[name + ".gamma"], self.p[name + ".beta"], 1e-5)

    def res(self, name, x, cond):
        h = F.mish(self.gn(f"{name}.norm1", self.conv1d(f"{name}.conv1", x)))
        h = h + self.linear(f"{name}.cond", F.mish(cond))[:, :, None]
        h = F.mish(self.gn(f"{name}.norm2", self.conv1d(f"{name}.conv2", h)))
        r = self.conv1d(f"{name}.residual", x) if f"{name}.residual.weight" in self.p else x
        return h + r

    def unet(self, x, cond):
        skips = []
        for i in range(self.levels):
            x = self.res(f"unet.downs.{i}.res2", self.res(f"unet.downs.{i}.res1", x, cond), cond)
            skips.append(x)
            if i + 1 < self.levels:
                x = self.conv1d(f"unet.downs.{i}.down.conv", x, 2)
        x = self.res("unet.mid2", self.res("unet.mid1", x, cond), cond)
        for i in range(self.levels - 1):
            x = torch.cat([x, skips.pop()], 1)
            x = self.res(f"unet.ups.{i}.res2", self.res(f"unet.ups.{i}.res1", x, cond), cond)
            if f"unet.ups.{i}.up.conv.weight" in self.p:
                b, c, length = x.shape
                y = self.conv1d(f"unet.ups.{i}.up.conv", x)  # [b, 2c, l]: phases (even, odd)
                x = y.transpose(1, 2).reshape(b, 2 * length, c).transpose(1, 2)
        x = F.mish(self.gn("unet.final_norm", self.conv1d("unet.final_conv", x)))
        return self.conv1d("unet.out", x)

    def map_encoder(self, m):
        i = 0
        while f"map_enc.convs.{i}.weight" in self.p:
            m = F.conv2d(m, self.p[f"map_enc.convs.{i}.weight"], self.p[f"map_enc.convs.{i}.bias"], 2, 1)
            c = m.shape[1]
            m = F.relu(self.gn(f"map_enc.norms.{i}", m, 8 if c % 8 == 0 else 1))
            i += 1
        return F.conv2d(m, self.p["map_enc.head.weight"], self.p["map_enc.head.bias"])

    def context(self, d):
        b, k = d["neigh_mask"].shape
        ego = self.mlp("ego_enc", d["ego_hist"], F.relu, True)
        nb = self.mlp("neigh_enc", d["neigh_hist"].flatten(0, 1), F.relu, True).view(b, k, -1)
        m = d["neigh_mask"][..., None]
        pooled = (nb * m + (m - 1) * 1e4).max(1).values * m.max(1).values
        return torch.cat([ego, pooled], 1), self.map_encoder(d["map"])

    def rollout(self, cur, actions):
        lim, dt = self.lim, self.dt
        acc = actions[..., :1].clamp(lim["acc_min"], lim["acc_max"])
        yr = actions[..., 1:].clamp(-lim["yaw_rate_max"], lim["yaw_rate_max"])
        v = (cur[:, None, 2:3] + torch.cumsum(acc * dt, 1)).clamp(0, lim["speed_max"])
        yaw = cur[:, None, 3:4] + torch.cumsum(yr * dt, 1)
        x = cur[:, None, 0:1] + torch.cumsum(v * torch.cos(yaw) * dt, 1)
        y = cur[:, None, 1:2] + torch.cumsum(v * torch.sin(yaw) * dt, 1)
        return torch.cat([x, y, v, yaw], 2)

    def embed(self, k):
        dim = self.cfg["denoiser"]["time_dim"]
        half = dim // 2
        scale = math.log(10000.0) / (max(half, 2) - 1)
        e = torch.exp(-torch.arange(half, dtype=torch.float64) * scale)
        a = k.double()[:, None] * e
        return torch.cat([torch.sin(a), torch.cos(a)], 1).float()

    def forward(self, xk, k, feat, grid, cur):
        states = self.rollout(cur, xk * self.astd + self.amean)
        pos = states[..., :2] * torch.tensor([1 / self.half, -1 / self.half])
        q = F.grid_sample(grid, pos[:, :, None, :], mode="bilinear", padding_mode="border",
                          align_corners=False)[..., 0]  # [b, c, t]
        inp = torch.cat([((states - self.smean) / self.sstd).transpose(1, 2), xk.transpose(1, 2), q], 1)
        temb = self.mlp("time_mlp", self.embed(k), F.mish, False)
        return self.unet(inp, torch.cat([temb, feat], 1)).transpose(1, 2)

    def loss(self, d, ac):
        x0 = (d["fut_actions"] - self.amean) / self.astd
        a = ac[d["k"]][:, None, None]
        xk = a.sqrt() * x0 + (1 - a).sqrt() * d["noise"]
        feat, grid = self.context(d)
        x0_hat = self.forward(xk, d["k"], feat, grid, d["cur"])
        states = self.rollout(d["cur"], x0_hat * self.astd + self.amean)
        ds = (states - self.smean) / self.sstd - (d["fut_states"] - self.smean) / self.sstd
        b, t = x0.shape[:2]
        return ((ds ** 2).sum() + ((x0_hat - x0) ** 2).sum()) / (b * t * 6)


def load_arrays(path):
    z = np.load(path)
    d = {}
    for name in ["ego_hist", "neigh_hist", "neigh_mask", "cur", "fut_states", "fut_actions", "noise"]:
        d[name] = torch.from_numpy(z[name])
    d["map"] = torch.from_numpy(z["map"])  # u8 codes, turned into values per batch
    d["k"] = torch.from_numpy(z["k"])
    ac = torch.from_numpy(z["alphas_cumprod"]).float() if "alphas_cumprod" in z else None
    return d, ac


def rows(d, lo, hi):
    out = {n: v[lo:hi] for n, v in d.items()}
    out["map"] = (out["map"].float() / 2)[:, None]
    return out


class Stream:
    """The exported batches, one `train-NNN.npz` file in memory at a time."""

    def __init__(self, directory, batch):
        self.dir, self.batch, self.file, self.data = directory, batch, None, None
        self.per_file = None

    def step(self, step):
        if self.per_file is None:
            first, _ = load_arrays(os.path.join(self.dir, "train-000.npz"))
            self.per_file, self.file, self.data = len(first["k"]) // self.batch, 0, first
        f = step // self.per_file
        if f != self.file:
            self.data, _ = load_arrays(os.path.join(self.dir, f"train-{f:03}.npz"))
            self.file = f
        lo = (step - f * self.per_file) * self.batch
        return rows(self.data, lo, lo + self.batch)


def check(stream, ckpt):
    cfg = tomllib.load(open(os.path.join(ckpt, "config.toml"), "rb"))
    val, ac = load_arrays(os.path.join(stream, "val.npz"))
    twin = Twin(read_safetensors(os.path.join(ckpt, "model.safetensors")), cfg)
    with torch.no_grad():
        print(f"{ckpt}: validation loss {twin.loss(rows(val, 0, len(val['k'])), ac).item():.6f}")


def train(stream, out):
    cfg = tomllib.load(open(os.path.join(stream, "config.toml"), "rb"))
    run = json.load(open(os.path.join(stream, "run.json")))
    val, ac = load_arrays(os.path.join(stream, "val.npz"))
    val = rows(val, 0, len(val["k"]))
    params = {n: t.requires_grad_() for n, t in read_safetensors(os.path.join(stream, "init", "model.safetensors")).items()}
    twin = Twin(params, cfg)
    ema_cfg = run["ema"]
    ema = {n: t.detach().clone() for n, t in params.items()}
    ema_twin = Twin(ema, cfg)
    opt = torch.optim.Adam(params.values(), lr=run["lr"], betas=tuple(run["adam_betas"]), eps=run["adam_epsilon"])
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.toml"), "wb") as f:
        f.write(open(os.path.join(stream, "config.toml"), "rb").read())
    b, steps, every = run["batch"], run["steps"], run["val_every"]
    data = Stream(stream, b)
    log = ["step,train_loss,val_loss"]
    window, started, updates = [], time.time(), 0
    for step in range(steps):
        loss = twin.loss(data.step(step), ac)
        opt.zero_grad()
        loss.backward()
        if run["clip_norm"] is not None:
            torch.nn.utils.clip_grad_norm_(params.values(), run["clip_norm"])
        opt.step()
        window.append(loss.item())
        done = step + 1
        if ema_cfg and done % ema_cfg["every"] == 0:
            decay = 0.0 if updates < ema_cfg["start"] // ema_cfg["every"] else ema_cfg["decay"]
            with torch.no_grad():
                for n, t in params.items():
                    ema[n].mul_(decay).add_(t.detach(), alpha=1 - decay)
            updates += 1
        if done % every == 0 or done == steps:
            with torch.no_grad():
                v = (ema_twin if ema_cfg else twin).loss(val, ac).item()
            log.append(f"{done},{sum(window) / len(window):.6f},{v:.6f}")
            window = []
            with open(os.path.join(out, "loss.csv"), "w") as f:
                f.write("\n".join(log) + "\n")
            write_safetensors(os.path.join(out, "model.safetensors"), ema if ema_cfg else params)
            rate = done / (time.time() - started)
            print(f"step {done}/{steps}  {log[-1]}  {rate:.2f} steps/s", flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("stream", help="the directory `motionkit trace export` wrote")
    ap.add_argument("out", nargs="?", help="checkpoint directory to train into")
    ap.add_argument("--check", help="only print the validation loss of this motionkit checkpoint")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.check:
        check(a.stream, a.check)
    elif a.out:
        train(a.stream, a.out)
    else:
        sys.exit("give OUT to train, or --check CKPT")
