#!/usr/bin/env python3
"""The same TD3, SAC and BC gradient steps as `saferl bench nn`, in PyTorch on CPU.

One thread, 256x256 ReLU networks, batch 256, the update order of saferl's
learner (which follows Stable-Baselines3). Prints JSON with updates/s and
the achieved GFLOP/s (counting the same GEMM FLOPs as saferl does).

    python3 benches/torch_update.py [--seconds 3]

Needs torch (pip install torch). CI does not run this.
"""

import argparse
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(sizes, out_act=None):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


def forward_flops(sizes):
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


class Critics(nn.Module):
    def __init__(self, obs, act, hidden):
        super().__init__()
        self.q1 = mlp([obs + act, *hidden, 1])
        self.q2 = mlp([obs + act, *hidden, 1])

    def forward(self, o, a):
        x = torch.cat([o, a], dim=1)
        return self.q1(x), self.q2(x)


class TD3:
    def __init__(self, obs, act, hidden=(256, 256)):
        self.actor = mlp([obs, *hidden, act], nn.Tanh())
        self.actor_t = mlp([obs, *hidden, act], nn.Tanh())
        self.actor_t.load_state_dict(self.actor.state_dict())
        self.critic = Critics(obs, act, hidden)
        self.critic_t = Critics(obs, act, hidden)
        self.critic_t.load_state_dict(self.critic.state_dict())
        self.aopt = torch.optim.Adam(self.actor.parameters(), lr=1e-3)
        self.copt = torch.optim.Adam(self.critic.parameters(), lr=1e-3)
        self.n = 0
        fa = forward_flops([obs, *hidden, act])
        fq = forward_flops([obs + act, *hidden, 1])
        self.flops = (fa + 2 * fq + 2 * fq + 4 * fq + (3 * fa + 2 * fq) / 2) * 256

    def update(self, o, a, r, no, d):
        with torch.no_grad():
            noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
            na = (self.actor_t(no) + noise).clamp(-1, 1)
            q1t, q2t = self.critic_t(no, na)
            y = r + 0.99 * (1 - d) * torch.min(q1t, q2t)
        q1, q2 = self.critic(o, a)
        loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.copt.zero_grad()
        loss.backward()
        self.copt.step()
        self.n += 1
        if self.n % 2 == 0:
            aloss = -self.critic.q1(torch.cat([o, self.actor(o)], 1)).mean()
            self.aopt.zero_grad()
            aloss.backward()
            self.aopt.step()
            with torch.no_grad():
                for net, tgt in ((self.actor, self.actor_t), (self.critic, self.critic_t)):
                    for p, pt in zip(net.parameters(), tgt.parameters()):
                        pt.mul_(0.995).add_(p, alpha=0.005)


class SAC:
    def __init__(self, obs, act, hidden=(256, 256)):
        self.act = act
        self.actor = mlp([obs, *hidden, 2 * act])
        self.critic = Critics(obs, act, hidden)
        self.critic_t = Critics(obs, act, hidden)
        self.critic_t.load_state_dict(self.critic.state_dict())
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.aopt = torch.optim.Adam(self.actor.parameters(), lr=1e-3)
        self.copt = torch.optim.Adam(self.critic.parameters(), lr=1e-3)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=1e-3)
        fa = forward_flops([obs, *hidden, 2 * act])
        fq = forward_flops([obs + act, *hidden, 1])
        self.flops = (2 * fa + 6 * fq + 4 * fq + 2 * fq + 2 * fa) * 256

    def sample(self, o):
        out = self.actor(o)
        mean, log_std = out[:, : self.act], out[:, self.act :].clamp(-20, 2)
        std = log_std.exp()
        eps = torch.randn_like(mean)
        u = mean + std * eps
        a = torch.tanh(u)
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(1, keepdim=True)
        logp = logp - torch.log(1 - a.pow(2) + 1e-6).sum(1, keepdim=True)
        return a, logp

    def update(self, o, a, r, no, d):
        a_pi, logp = self.sample(o)
        alpha = self.log_alpha.exp().detach()
        aloss = -(self.log_alpha * (logp + -self.act).detach()).mean()
        self.alpha_opt.zero_grad()
        aloss.backward()
        self.alpha_opt.step()
        with torch.no_grad():
            na, nlogp = self.sample(no)
            q1t, q2t = self.critic_t(no, na)
            y = r + 0.99 * (1 - d) * (torch.min(q1t, q2t) - alpha * nlogp)
        q1, q2 = self.critic(o, a)
        loss = 0.5 * (F.mse_loss(q1, y) + F.mse_loss(q2, y))
        self.copt.zero_grad()
        loss.backward()
        self.copt.step()
        q1p, q2p = self.critic(o, a_pi)
        ploss = (alpha * logp - torch.min(q1p, q2p)).mean()
        self.aopt.zero_grad()
        ploss.backward()
        self.aopt.step()
        with torch.no_grad():
            for p, pt in zip(self.critic.parameters(), self.critic_t.parameters()):
                pt.mul_(0.995).add_(p, alpha=0.005)


class BC:
    """Behaviour cloning's step (learner/src/bc.rs): SAC's squashed Gaussian
    actor by maximum likelihood of the expert's (s, a), log std in [-3, 2]."""

    def __init__(self, obs, act, hidden=(256, 256)):
        self.act = act
        self.actor = mlp([obs, *hidden, 2 * act])
        self.opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4)
        self.flops = 3 * forward_flops([obs, *hidden, 2 * act]) * 256

    def update(self, o, a, r, no, d):
        out = self.actor(o)
        mean, log_std = out[:, : self.act], out[:, self.act :].clamp(-3, 2)
        a = a.clamp(-0.999, 0.999)
        u = torch.atanh(a)
        logp = (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(1)
        loss = -(logp - torch.log(1 - a.pow(2)).sum(1)).mean()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()


def rate(seconds, f):
    f()
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        f()
        n += 1
    return n / (time.perf_counter() - start)


def best_rate(seconds, f, chunk=20):
    """Best of chunks, as saferl's profile_update reports: robust to other load."""
    f()
    best, start = 0.0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        t = time.perf_counter()
        for _ in range(chunk):
            f()
        best = max(best, chunk / (time.perf_counter() - t))
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    out = {"torch": torch.__version__, "threads": torch.get_num_threads()}
    a = torch.randn(256, 256)
    b = torch.randn(256, 256)
    mm = rate(args.seconds / 2, lambda: torch.mm(a, b))
    out["sgemm_256_gflops"] = mm * 2 * 256**3 / 1e9
    shapes = [(name + suffix, cls, obs, act)
              for suffix, obs, act in (("", 3, 1), ("_17x6", 17, 6))
              for name, cls in (("td3", TD3), ("sac", SAC), ("bc", BC))]
    for name, cls, obs, act in shapes:
        agent = cls(obs, act)
        o, no = torch.randn(256, obs), torch.randn(256, obs)
        x = torch.rand(256, act) * 2 - 1
        r, d = torch.randn(256, 1), (torch.rand(256, 1) < 0.01).float()
        ups = rate(args.seconds, lambda: agent.update(o, x, r, no, d))
        best = best_rate(args.seconds, lambda: agent.update(o, x, r, no, d))
        out[name] = {
            "updates_per_s": ups,
            "best_updates_per_s": best,
            "ms_per_update": 1e3 / ups,
            "gflops": ups * agent.flops / 1e9,
            "best_gflops": best * agent.flops / 1e9,
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
