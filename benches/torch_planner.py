#!/usr/bin/env python3
"""The planner step of `saferl bench planner`, in PyTorch on CPU (one thread).

The same computation as saferl's planner at the thesis's settings: CEM
(eq. 2.4) with population 100 + 5 actor trajectories, 20 elites, 5
iterations, horizon 5, 4 particles per sequence through each of 5 ensemble
members (4 x 200 SiLU, Gaussian head with soft-bounded log-variance, sampled
next states), terminal value min(Q1, Q2)(s_H, pi(s_H)) with 256 x 256 twin
critics and a 256 x 256 SAC actor, 17-dim state, 6-dim action. The ensemble
runs as batched matrix products (torch.baddbmm), the way the authors'
EnsembleFC layers do. Prints JSON: ms per action (best chunk of wall time,
and thread CPU time), GFLOP/s counting the same GEMM FLOPs as saferl.

    taskset -c 1 python3 benches/torch_planner.py [--seconds 10]

Needs torch. CI does not run this.
"""

import argparse
import json
import time

import torch
import torch.nn.functional as F

OBS, ACT, H, POP, NACT, ELITES, ITERS, PART, MEMBERS = 17, 6, 5, 100, 5, 20, 5, 4, 5
HID, QH = 200, 256
ALPHA, GAMMA = 0.25, 0.99
D = OBS + 1  # targets: delta-state, reward


def flops_forward(sizes):
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


class Ensemble:
    """MEMBERS x MLP [OBS + ACT, 200, 200, 200, 200, 2 D], SiLU."""

    def __init__(self, gen):
        sizes = [OBS + ACT, HID, HID, HID, HID, 2 * D]
        self.w, self.b = [], []
        for i, o in zip(sizes[:-1], sizes[1:]):
            self.w.append(torch.randn(MEMBERS, i, o, generator=gen) / (2 * i**0.5))
            self.b.append(torch.zeros(MEMBERS, 1, o))
        self.mu = torch.randn(OBS + ACT, generator=gen) * 0.1
        self.sigma = torch.rand(OBS + ACT, generator=gen) + 0.5
        self.max_lv = torch.full((D,), 0.5)
        self.min_lv = torch.full((D,), -10.0)
        self.flops = flops_forward(sizes)

    def step(self, s, a):
        """s: [E, N, OBS], a: [E, N, ACT] -> sampled next state, reward."""
        x = (torch.cat([s, a], dim=-1) - self.mu) / self.sigma
        for l in range(len(self.w)):
            x = torch.baddbmm(self.b[l], x, self.w[l])
            if l + 1 < len(self.w):
                x = F.silu(x)
        mean, raw = x[..., :D], x[..., D:]
        lv = self.max_lv - F.softplus(self.max_lv - raw)
        lv = self.min_lv + F.softplus(lv - self.min_lv)
        sample = mean + torch.exp(0.5 * lv) * torch.randn_like(mean)
        return s + sample[..., :OBS], sample[..., OBS]


def mlp(sizes, gen):
    layers = []
    for i, o in zip(sizes[:-1], sizes[1:]):
        lin = torch.nn.Linear(i, o)
        with torch.no_grad():
            lin.weight.copy_(torch.randn(o, i, generator=gen) / i**0.5)
        layers.append(lin)
    return layers


def run(layers, x):
    for i, lin in enumerate(layers):
        x = lin(x)
        if i + 1 < len(layers):
            x = F.relu(x)
    return x


class Planner:
    def __init__(self, seed=0):
        gen = torch.Generator().manual_seed(seed)
        self.model = Ensemble(gen)
        # SAC actor: trunk + mean head (the deterministic action needs only the mean).
        self.actor = mlp([OBS, QH, QH, ACT], gen)
        self.q = [mlp([OBS + ACT, QH, QH, 1], gen) for _ in range(2)]
        self.prev = torch.zeros(H, ACT)
        f_actor = flops_forward([OBS, QH, QH, ACT])
        f_q = flops_forward([OBS + ACT, QH, QH, 1])
        rows = (POP + NACT) * PART * MEMBERS
        self.flops = (
            ITERS * (H * rows * self.model.flops + rows * (f_actor + 2 * f_q))
            + H * NACT * f_actor
            + (H - 1) * NACT * self.model.flops
            + f_actor
        )

    def pi(self, s):
        return torch.tanh(run(self.actor, s))

    def returns(self, s0, seqs):
        """Mean return over every (member, particle) of each sequence [S, H, ACT]."""
        S = seqs.shape[0]
        s = s0.expand(MEMBERS, S * PART, OBS)
        a_all = seqs.repeat_interleave(PART, dim=0).unsqueeze(0).expand(MEMBERS, -1, -1, -1)
        ret = torch.zeros(MEMBERS, S * PART)
        disc = 1.0
        for t in range(H):
            s, r = self.model.step(s, a_all[:, :, t])
            ret += disc * r
            disc *= GAMMA
        flat = s.reshape(-1, OBS)
        a_h = self.pi(flat)
        x = torch.cat([flat, a_h], dim=-1)
        q = torch.minimum(run(self.q[0], x), run(self.q[1], x)).reshape(MEMBERS, S * PART)
        ret += disc * q
        return ret.reshape(MEMBERS, S, PART).mean(dim=(0, 2))

    def act(self, obs):
        s0 = obs.reshape(1, 1, OBS)
        # CEM-AG: actor trajectories, each step on a random member.
        a_traj = torch.zeros(NACT, H, ACT)
        s = obs.expand(NACT, OBS)
        for t in range(H):
            a = self.pi(s)
            a_traj[:, t] = a
            if t + 1 < H:
                nxt, _ = self.model.step(s.unsqueeze(0).expand(MEMBERS, -1, -1), a.unsqueeze(0).expand(MEMBERS, -1, -1))
                pick = torch.randint(MEMBERS, (NACT,))
                s = nxt[pick, torch.arange(NACT)]
        _ = self.pi(obs.reshape(1, OBS))  # pi(s_0) for the actor-distance diagnostic
        mean = torch.cat([self.prev[1:], self.prev[-1:]])
        var = torch.full((H, ACT), 0.25)
        for _ in range(ITERS):
            std = torch.minimum(var, torch.minimum((mean + 1) / 2, (1 - mean) / 2) ** 2).sqrt()
            z = torch.randn(POP, H, ACT)
            bad = z.abs() > 2
            while bad.any():
                z[bad] = torch.randn(int(bad.sum()))
                bad = z.abs() > 2
            seqs = torch.cat([(mean + std * z).clamp(-1, 1), a_traj])
            ret = self.returns(s0, seqs)
            elites = seqs[torch.topk(ret, ELITES).indices]
            mean = ALPHA * elites.mean(0) + (1 - ALPHA) * mean
            var = ALPHA * elites.var(0, unbiased=False) + (1 - ALPHA) * var
        self.prev = mean
        return mean[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--chunk", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    p = Planner()
    obs = torch.randn(OBS)
    with torch.inference_mode():
        p.act(obs)
        start, n = time.perf_counter(), 0
        best, best_cpu = float("inf"), float("inf")
        while time.perf_counter() - start < args.seconds:
            t, c = time.perf_counter(), time.thread_time()
            for _ in range(args.chunk):
                p.act(obs)
            best = min(best, (time.perf_counter() - t) / args.chunk)
            best_cpu = min(best_cpu, (time.thread_time() - c) / args.chunk)
            n += args.chunk
        mean = (time.perf_counter() - start) / n
    gflop = p.flops / 1e9
    print(
        json.dumps(
            {
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "ms_per_action": 1e3 * best,
                "mean_ms_per_action": 1e3 * mean,
                "cpu_ms_per_action": 1e3 * best_cpu,
                "gflop_per_action": gflop,
                "gflops": gflop / best,
                "cpu_gflops": gflop / best_cpu,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
