#!/usr/bin/env python3
"""One AIRL reward update (learner/src/airl.rs) in PyTorch on CPU, the same
work as `saferl bench nn airl`: 100 discriminator steps, each on 256 expert
and 256 agent transitions of hopper's sizes (11-d states, 3-d actions):
g(s) and h(s), h(s') (two 256 x 256 ReLU networks each), f = g + gamma (1 -
done) h(s') - h(s), the logit f - log pi(a | s) under the agent's current
SAC policy (11 -> 256 -> 256 -> 6, no gradient), clamped, binary
cross-entropy, one Adam step (lr 1e-4) on g and h. One thread. Prints JSON:
seconds per update and the GFLOP/s of the FLOP count saferl uses
(`Airl::flops_per_update`: g forward and backward, h on s and s' forward
and backward).

    python3 benches/torch_airl.py [--updates 5]

Needs torch (pip install torch). CI does not run this.
"""

import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

OBS, ACT, HIDDEN = 11, 3, [256, 256]
STEPS, BATCH, GAMMA, LOGIT_CLAMP = 100, 256, 0.99, 10.0


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def fwd_flops(sizes):
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def log_pi(policy, s, a):
    """SAC's squashed-Gaussian log-density of recorded actions."""
    out = policy(s)
    mean, log_std = out[:, :ACT], out[:, ACT:].clamp(-20, 2)
    a = a.clamp(-0.999, 0.999)
    u = torch.atanh(a)
    logp = (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(1)
    return logp - torch.log(1 - a.pow(2)).sum(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    g, h = mlp([OBS, *HIDDEN, 1]), mlp([OBS, *HIDDEN, 1])
    policy = mlp([OBS, *HIDDEN, 2 * ACT])
    opt = torch.optim.Adam(list(g.parameters()) + list(h.parameters()), lr=1e-4)
    n = 100_000
    data = {
        who: (torch.randn(n, OBS), torch.rand(n, ACT) * 2 - 1, torch.randn(n, OBS), (torch.rand(n) < 0.001).float())
        for who in ("expert", "agent")
    }
    labels = torch.cat([torch.ones(BATCH), torch.zeros(BATCH)])

    def update():
        for _ in range(STEPS):
            parts = []
            for who in ("expert", "agent"):
                idx = torch.randint(n, (BATCH,))
                parts.append([x[idx] for x in data[who]])
            s, a, s2, done = (torch.cat([e, q]) for e, q in zip(*parts))
            with torch.no_grad():
                lp = log_pi(policy, s, a)
            f = g(s).squeeze(1) + GAMMA * (1 - done) * h(s2).squeeze(1) - h(s).squeeze(1)
            loss = F.binary_cross_entropy_with_logits((f - lp).clamp(-LOGIT_CLAMP, LOGIT_CLAMP), labels)
            opt.zero_grad()
            loss.backward()
            opt.step()

    flops = STEPS * 2 * BATCH * (3 * fwd_flops([OBS, *HIDDEN, 1]) + 6 * fwd_flops([OBS, *HIDDEN, 1]))
    update()
    times = []
    for _ in range(args.updates):
        t = time.perf_counter()
        update()
        times.append(time.perf_counter() - t)
    s = sum(times) / len(times)
    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "s_per_update": s,
        "best_s_per_update": min(times),
        "gflop_per_update": flops / 1e9,
        "gflops": flops / s / 1e9,
    }, indent=2))


if __name__ == "__main__":
    main()
