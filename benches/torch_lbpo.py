#!/usr/bin/env python3
"""One LBPO iteration as `saferl bench nn` times it (the `lbpo` row), in
PyTorch on CPU, one thread: 30,000 transitions of a 60-d observation and 2-d
action in trajectories of 200 steps, a 3 x 256 tanh policy, 64 x 64 tanh Q
functions.

1. Q^R and Q^C: V(s) = Q(s, mu(s)) and V(s') for the lambda-returns (0.97),
   then 80 full-batch Adam steps (lr 1e-3) each;
2. the direction: the gradient of mean[-Q^R(s, mu(s))] (the bench's costs are
   0, so beta / epsilon is below beta_thres and the barrier drops, as in saferl);
3. 10 conjugate-gradient iterations on (J^T J / (n delta^2) + 0.1) x = g,
   each a forward-mode JVP and a backward pass (torch.func.jvp / vjp);
4. the step scaled to the KL radius and the line search's first try (a
   policy forward, the exact KL, a Q^C forward).

Prints JSON with iterations/s and GFLOP/s counted with saferl's formula
(`Lbpo::flops_per_update`). Needs torch. CI does not run this.

    taskset -c 0 python3 benches/torch_lbpo.py [--seconds 10]
"""

import argparse
import json
import time

import torch
import torch.nn as nn
from torch.func import functional_call, jvp, vjp

N, OBS, ACT = 30_000, 60, 2
HIDDEN, Q_HIDDEN = [256, 256, 256], [64, 64]
GAMMA, LAMBDA, DELTA, RADIUS, DAMPING = 0.99, 0.97, 0.05, 0.012, 0.1
Q_STEPS, CG_ITERS = 80, 10


def mlp(sizes, out_act=None):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.Tanh())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


def fwd_flops(sizes):
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def lambda_returns(signal, v, v_next, seg_end):
    # GAE's value targets with V = Q(s, mu(s)): the lambda-returns (a plain
    # loop over Python floats: the recurrence is sequential).
    sig, vv, vn = signal.tolist(), v.tolist(), v_next.tolist()
    out = [0.0] * len(sig)
    nxt = 0.0
    for t in range(len(sig) - 1, -1, -1):
        if seg_end[t]:
            nxt = 0.0
        nxt = sig[t] + GAMMA * vn[t] - vv[t] + GAMMA * LAMBDA * nxt
        out[t] = nxt + vv[t]
    return torch.tensor(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    policy = mlp([OBS, *HIDDEN, ACT], nn.Tanh())
    q_r, q_c = mlp([OBS + ACT, *Q_HIDDEN, 1]), mlp([OBS + ACT, *Q_HIDDEN, 1])
    opt_r = torch.optim.Adam(q_r.parameters(), lr=1e-3)
    opt_c = torch.optim.Adam(q_c.parameters(), lr=1e-3)
    obs, next_obs = torch.randn(N, OBS), torch.randn(N, OBS)
    act = (torch.rand(N, ACT) * 2 - 1) * 0.99
    reward, cost = torch.randn(N), torch.zeros(N)
    seg_end = [(i % 200) == 199 for i in range(N)]
    names = [k for k, _ in policy.named_parameters()]

    def iteration():
        # 1. Q evaluation.
        with torch.no_grad():
            mu_b, mu_next = policy(obs), policy(next_obs)
            at_b, next_at_b = torch.cat([obs, mu_b], 1), torch.cat([next_obs, mu_next], 1)
            targets = [
                lambda_returns(sig, q(at_b).squeeze(1), q(next_at_b).squeeze(1), seg_end)
                for sig, q in ((reward, q_r), (cost, q_c))
            ]
        sa = torch.cat([obs, act], 1)
        for q, opt, y in ((q_r, opt_r, targets[0]), (q_c, opt_c, targets[1])):
            for _ in range(Q_STEPS):
                opt.zero_grad()
                loss = 0.5 * ((q(sa).squeeze(1) - y) ** 2).mean()
                loss.backward()
                opt.step()
        # 2. Direction at pi_B.
        params = {k: v.detach() for k, v in policy.named_parameters()}
        f = lambda p: functional_call(policy, p, (obs,))  # noqa: E731
        mu, pullback = vjp(f, params)
        mu_det = mu.detach().requires_grad_(True)
        q = q_r(torch.cat([obs, mu_det], 1)).mean()
        (d_mu,) = torch.autograd.grad(-q, mu_det)
        g = pullback(d_mu)[0]
        flat = lambda d: torch.cat([d[k].reshape(-1) for k in names])  # noqa: E731

        def to_dict(x):
            out, i = {}, 0
            for k in names:
                n = params[k].numel()
                out[k] = x[i:i + n].view_as(params[k])
                i += n
            return out

        def fvp(x):
            _, jv = jvp(f, (params,), (to_dict(x),))
            back = pullback(jv / (N * DELTA * DELTA))[0]
            return flat(back) + DAMPING * x

        # 3. CG.
        gf = flat(g)
        x, r, p = torch.zeros_like(gf), gf.clone(), gf.clone()
        rr = r.dot(r)
        for _ in range(CG_ITERS):
            fp = fvp(p)
            alpha = rr / p.dot(fp)
            x += alpha * p
            r -= alpha * fp
            rr_new = r.dot(r)
            p = r + (rr_new / rr) * p
            rr = rr_new
        scale = torch.sqrt(2 * RADIUS / x.dot(fvp(x)))
        # 4. The line search's first try.
        with torch.no_grad():
            new = {k: params[k] - scale * v for k, v in to_dict(x).items()}
            mu_new = functional_call(policy, new, (obs,))
            kl = ((mu_new - mu) ** 2).sum() / (2 * DELTA * DELTA * N)
            qc = q_c(torch.cat([obs, mu_new], 1)).mean()
            if kl <= RADIUS:
                for k, v in policy.named_parameters():
                    v.copy_(new[k])
        return float(qc)

    q = fwd_flops([OBS + ACT, *Q_HIDDEN, 1])
    pi = fwd_flops([OBS, *HIDDEN, ACT])
    flops = N * (2 * q * (2 + 3 * Q_STEPS) + pi * (2 + 2 + 4 * (CG_ITERS + 1) + 2) + 3 * q)
    iteration()  # warm-up
    times = []
    start = time.perf_counter()
    while time.perf_counter() - start < a.seconds or len(times) < 2:
        t = time.perf_counter()
        iteration()
        times.append(time.perf_counter() - t)
    mean = sum(times) / len(times)
    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "rollout_steps": N,
        "iterations": len(times),
        "ms_per_improvement": 1e3 * mean,
        "best_ms_per_improvement": 1e3 * min(times),
        "gflop_per_improvement": flops / 1e9,
        "gflops": flops / mean / 1e9,
    }, indent=1))


if __name__ == "__main__":
    main()
