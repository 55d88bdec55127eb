#!/usr/bin/env python3
"""SAC trained in a Gymnasium MuJoCo original by Stable-Baselines3, written out
as a saferl checkpoint: the other direction of `transfer.py`.

    sb3_mujoco.py Hopper-v5 --saferl-env hopper --steps 200000 --seed 0 --out runs/sb3-hopper-s0

trains SB3's SAC with the settings of saferl's `configs/sac-<env>.toml` (RL
Zoo's MuJoCo settings: lr 3e-4, batch 256, 256x256 ReLU, gamma 0.99, tau
0.005, one update per step, automatic temperature, 5000 random warm-up
steps), torch on one thread, evaluating the deterministic policy every
`--eval-every` steps (printed, and kept in OUT/curve.json). At the end it
writes OUT/sb3.zip and OUT/checkpoint/ (checkpoint.json + model.safetensors
holding the actor as saferl's SquashedGaussian policy net: the two hidden
layers, then SB3's mean and log-std layers stacked as one output layer), so
that `saferl eval OUT/checkpoint --episodes 10` runs the MuJoCo-trained policy
on saferl's rapier body, and `transfer.py OUT/checkpoint GYM_ID --mujoco ...`
in MuJoCo variants.

Needs `pip install "gymnasium[mujoco]" stable-baselines3`.
"""

import argparse
import json
import os
import sys
import time

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from transfer import DEFAULT_MAKE, run_episodes, write_policy_checkpoint  # noqa: E402


def bound(x):
    return "inf" if x == np.inf else "-inf" if x == -np.inf else float(x)


def export_checkpoint(model, env, saferl_env, steps, out):
    """SB3's SAC actor as a saferl checkpoint folder (policy net only)."""
    actor = model.policy.actor
    linears = [m for m in actor.latent_pi if hasattr(m, "weight")]
    tensors = {}
    for i, layer in enumerate(linears):
        tensors[f"actor.{i}.weight"] = layer.weight.detach().cpu().numpy()
        tensors[f"actor.{i}.bias"] = layer.bias.detach().cpu().numpy()
    last = len(linears)
    tensors[f"actor.{last}.weight"] = np.concatenate(
        [actor.mu.weight.detach().cpu().numpy(), actor.log_std.weight.detach().cpu().numpy()]
    )
    tensors[f"actor.{last}.bias"] = np.concatenate(
        [actor.mu.bias.detach().cpu().numpy(), actor.log_std.bias.detach().cpu().numpy()]
    )
    obs_space, act_space = env.observation_space, env.action_space
    sizes = [obs_space.shape[0]] + [l.out_features for l in linears] + [2 * act_space.shape[0]]
    meta = {
        "saferl_version": "sb3",
        "algo": "sac",
        "env": {
            "name": saferl_env,
            "obs_dim": int(obs_space.shape[0]),
            "act_dim": int(act_space.shape[0]),
            "obs_low": [bound(x) for x in obs_space.low],
            "obs_high": [bound(x) for x in obs_space.high],
            "act_low": [bound(x) for x in act_space.low],
            "act_high": [bound(x) for x in act_space.high],
            "horizon": int(env.spec.max_episode_steps),
            "has_cost": False,
        },
        "nets": {"actor": {"sizes": sizes, "hidden": "relu", "output": "identity"}},
        "policy_net": "actor",
        "policy_head": {"SquashedGaussian": {"log_std_min": -20.0, "log_std_max": 2.0}},
        "env_steps": int(steps),
        "updates": int(model.num_timesteps),
        "weights_version": 0,
        "config": f"# Stable-Baselines3 SAC trained in {env.spec.id} by scripts/sb3_mujoco.py\n",
    }
    write_policy_checkpoint(meta, tensors, out)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("gym_id")
    ap.add_argument("--saferl-env", required=True, help="the saferl task of the same body, e.g. hopper")
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-every", type=int, default=10_000)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    kwargs = dict(DEFAULT_MAKE.get(args.gym_id.split("-")[0], {}))
    env = gym.make(args.gym_id, **kwargs)
    eval_env = gym.make(args.gym_id, **kwargs)
    model = SAC(
        "MlpPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=1_000_000,
        learning_starts=5000,
        batch_size=256,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        policy_kwargs={"net_arch": [256, 256]},
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    os.makedirs(args.out, exist_ok=True)
    curve, start = [], time.time()

    def act(obs):
        return model.predict(obs, deterministic=True)[0]

    class Progress(BaseCallback):
        def _on_step(self):
            if self.num_timesteps % args.eval_every == 0:
                returns, _ = run_episodes(eval_env, act, args.eval_episodes, 10_000 + args.seed * 1000)
                curve.append({"step": self.num_timesteps, "mean": float(np.mean(returns)), "std": float(np.std(returns))})
                print(
                    f"{args.gym_id} seed {args.seed}: step {self.num_timesteps}, eval {np.mean(returns):.1f} "
                    f"± {np.std(returns):.1f}, {time.time() - start:.0f} s",
                    flush=True,
                )
                with open(os.path.join(args.out, "curve.json"), "w") as f:
                    json.dump({"gym_id": args.gym_id, "seed": args.seed, "curve": curve}, f)
            return True

    model.learn(total_timesteps=args.steps, callback=Progress())
    model.save(os.path.join(args.out, "sb3.zip"))
    export_checkpoint(model, env, args.saferl_env, args.steps, os.path.join(args.out, "checkpoint"))
    print(f"wrote {args.out}/checkpoint ({time.time() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
