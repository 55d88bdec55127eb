#!/usr/bin/env python3
"""One f-IRL reward update (thesis Algorithm 2's reward side) in PyTorch on
CPU, the same work as `saferl bench nn firl`: 1200 discriminator steps
(11 -> 128 -> 128 -> 1 tanh, BCE on 800 expert and 800 agent states, logits
clamped to +-10, Adam 3e-4, weight decay 1e-4), then the covariance loss
over 10 agent and 10 expert trajectories of 1000 states (reward net
11 -> 64 -> 64 -> 1 ReLU, clamped to +-10) and one Adam step, on random
hopper-sized states. One thread. Prints JSON: seconds per update and the
GFLOP/s of the same GEMM FLOP count saferl uses (forward 2 m k n per
layer, backward twice that).

    python3 benches/torch_firl.py [--updates 3]

Needs torch (pip install torch). CI does not run this.
"""

import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

OBS, T, TRAJ = 11, 1000, 10
DISC, REWARD = [OBS, 128, 128, 1], [OBS, 64, 64, 1]
STEPS, BATCH = 1200, 800


def mlp(sizes, act):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(act())
    return nn.Sequential(*layers)


def fwd_flops(sizes):
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    disc, reward = mlp(DISC, nn.Tanh), mlp(REWARD, nn.ReLU)
    d_opt = torch.optim.Adam(disc.parameters(), lr=3e-4, weight_decay=1e-4)
    r_opt = torch.optim.Adam(reward.parameters(), lr=1e-4, weight_decay=1e-3)
    expert = torch.randn(4 * T, OBS)
    agent = torch.randn(100 * T, OBS)
    labels = torch.cat([torch.ones(BATCH, 1), torch.zeros(BATCH, 1)])

    def update():
        for _ in range(STEPS):
            x = torch.cat([expert[torch.randint(len(expert), (BATCH,))],
                           agent[torch.randint(len(agent), (BATCH,))]])
            loss = F.binary_cross_entropy_with_logits(disc(x).clamp(-10, 10), labels)
            d_opt.zero_grad()
            loss.backward()
            d_opt.step()
        # 10 newest agent trajectories and 10 expert ones resampled.
        states = torch.cat([agent[-TRAJ * T:], expert[torch.randint(len(expert), (TRAJ * T,))]])
        with torch.no_grad():
            h = -disc(states).clamp(-10, 10).exp()  # FKL's h_f
        r = reward(states).clamp(-10, 10)
        t1 = h.view(2 * TRAJ, T).sum(1)
        t2 = r.view(2 * TRAJ, T).sum(1)
        loss = ((t1 * t2).mean() - t1.mean() * t2.mean()) / T
        r_opt.zero_grad()
        loss.backward()
        r_opt.step()

    update()  # warm-up
    start = time.perf_counter()
    for _ in range(args.updates):
        update()
    per = (time.perf_counter() - start) / args.updates
    n = 2 * TRAJ * T
    flops = STEPS * 2 * BATCH * 3 * fwd_flops(DISC) + n * (fwd_flops(DISC) + 3 * fwd_flops(REWARD))
    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "seconds_per_update": per,
        "gflop_per_update": flops / 1e9,
        "gflops": flops / per / 1e9,
    }))


if __name__ == "__main__":
    main()
