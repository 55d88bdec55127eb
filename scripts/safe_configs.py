#!/usr/bin/env python3
"""Write the safe-RL configs of thesis chapter 4: `configs/<algo>-<task>.toml`
for LBPO and its baselines on the eight point/car tasks, and
`configs/<task>-safe-init.toml`, the safe initial policy every method starts
from (`--init RUN_DIR`).

Settings: thesis Table 4.4 and section 4.5.3 (N = 30 trajectories of 1000
steps per iteration, 3 x 256 policies for every method, beta per task, cost
limit 25); the budget counts the summed episode cost, as Safety Gym's limit
does and as the authors' code did (`budget = "episode"`; the thesis's D(s0)
is discounted); PPO and PPO-Lagrangian run about the authors' 80 policy
steps per iteration as 10 epochs of 10 minibatches.

Usage: scripts/safe_configs.py   (rewrites the files; run from anywhere)
"""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TASKS = ["point-goal1", "point-goal2", "point-push1", "point-push2",
         "car-goal1", "car-goal2", "car-push1", "car-push2"]
# Thesis 4.5.3: beta 0.005 but CarGoal2 0.008 and PointGoal2 0.01.
BETA = {"point-goal2": 0.01, "car-goal2": 0.008}
ROLLOUT = 30_000
STEPS = 3_000_000

HEADER = """# {what} on {task} (Safety Gym's {gym}), thesis chapter 4: written by
# scripts/safe_configs.py. Start it from the task's safe initial policy:
#   saferl run configs/{task}-safe-init.toml --out runs/{task}-safe-init
#   saferl run configs/{name}.toml --init runs/{task}-safe-init
"""

COMMON = """[run]
name = "{name}"
seed = 0
env_steps = {steps}

[env]
name = "{task}"

[agent]
algo = "{algo}"
hidden = [256, 256, 256]
activation = "tanh"
actor_lr = 3e-4
critic_lr = 1e-3
gamma = 0.99
warmup_steps = 0

[actor]
batch_steps = 1000

[eval]
episodes = 5
every_steps = 150000
"""

WHAT = {
    "lbpo": "LBPO",
    "backtrack": "BACKTRACK (eq. 4.15)",
    "sddpg": "SDDPG with the a-projection",
    "cpo": "CPO",
    "ppo": "PPO (unconstrained)",
    "ppo-lagrangian": "PPO-Lagrangian",
}


def gym_name(task):
    robot, rest = task.split("-")
    return robot.capitalize() + rest[:-1].capitalize() + rest[-1]


def table(algo, task):
    if algo == "lbpo":
        return (f"[lbpo]\nrollout_steps = {ROLLOUT}\ncost_limit = 25.0\n"
                f"budget = \"episode\"\nbeta = {BETA.get(task, 0.005)}\n")
    if algo in ("backtrack", "sddpg"):
        return f"[{algo}]\nrollout_steps = {ROLLOUT}\ncost_limit = 25.0\nbudget = \"episode\"\n"
    if algo == "cpo":
        return f"[cpo]\nrollout_steps = {ROLLOUT}\ncost_limit = 25.0\n"
    ppo = (f"rollout_steps = {ROLLOUT}\nepochs = 10\nminibatch_size = 3000\n"
           "gae_lambda = 0.97\ninit_log_std = -0.5\n")
    if algo == "ppo":
        return "[ppo]\n" + ppo
    return "[ppo-lagrangian]\ncost_limit = 25.0\n\n[ppo-lagrangian.ppo]\n" + ppo


SAFE_INIT = """# The safe initial policy on {task} (Safety Gym's {gym}) for every safe
# method (thesis 4.3: "pretraining the policy using standard RL methods to
# minimize the cumulative cost"): PPO on the negated cost with the safe
# methods' 3 x 256 tanh layers; `--init RUN_DIR` starts them from its final
# checkpoint (its Gaussian's mean rows start LBPO's deterministic policy).
# Not TD3: on a cost that is zero almost everywhere its deterministic tanh
# actor drifted to the saturated action (-1, -1), whose gradient vanishes,
# and circled into hazards in 22 % of episodes (point-goal1: mean episode
# cost 36 under LBPO's noise). PPO's Gaussian starts at mean 0 and learns to
# leave the hazards' area (point-goal1, 300k steps: deterministic episode
# cost 1.8 over 30 episodes, return -17.4). Written by scripts/safe_configs.py.
[run]
name = "{task}-safe-init"
seed = 0
env_steps = 300000

[env]
name = "{task}"

[agent]
algo = "ppo"
objective = "minimise-cost"
hidden = [256, 256, 256]
activation = "tanh"
actor_lr = 3e-4
critic_lr = 1e-3
gamma = 0.99
warmup_steps = 0

[actor]
batch_steps = 1000

[eval]
episodes = 10
every_steps = 60000

[ppo]
rollout_steps = 30000
epochs = 10
minibatch_size = 3000
gae_lambda = 0.97
init_log_std = -0.5
"""


def main():
    for task in TASKS:
        gym = gym_name(task)
        path = os.path.join(ROOT, "configs", f"{task}-safe-init.toml")
        with open(path, "w") as f:
            f.write(SAFE_INIT.format(task=task, gym=gym))
        for algo, what in WHAT.items():
            name = f"{algo}-{task}"
            text = HEADER.format(what=what, task=task, gym=gym, name=name)
            text += COMMON.format(name=name, steps=STEPS, task=task, algo=algo)
            text += "\n" + table(algo, task)
            with open(os.path.join(ROOT, "configs", name + ".toml"), "w") as f:
                f.write(text)
    print(f"wrote {len(TASKS) * (len(WHAT) + 1)} configs")


if __name__ == "__main__":
    main()
