#!/usr/bin/env python3
"""A saferl policy in the Gymnasium original of its task (sim-to-sim transfer).

Reads a saferl checkpoint folder (its `model.safetensors` with numpy alone,
no torch, and `checkpoint.json` for the network shapes, activations and the
policy head), runs the policy deterministically (SAC: tanh of the mean; TD3,
LBPO: the network's output) in the Gymnasium environment, and prints one
JSON object: the episode returns, their mean and standard deviation.

Usage: transfer.py CHECKPOINT GYM_ID [--episodes 10] [--seed 0] [--json OUT] [--make KEY=VALUE ...]
                   [--mujoco KEY=VALUE ...]

e.g. `transfer.py runs/sac-half-cheetah-s0/checkpoints/final HalfCheetah-v5`
(needs `pip install "gymnasium[mujoco]"`). saferl's locomotion tasks observe
Gymnasium v5's vectors in the same order and take actions in [-1, 1] scaled
to the same bounds, so the policy is fed the Gymnasium observation as it is.
`--make KEY=VALUE` passes a keyword to `gymnasium.make` (values read as JSON
where they parse, e.g. `--make include_cfrc_ext_in_observation=false`); Ant-v5
gets that one by default, since saferl's ant observes the 27 numbers without
the contact forces. `--mujoco KEY=VALUE` changes the original's own physics
(its contact cone, integrator, contact time constant: `set_mujoco_options`),
to see how much of a policy's return hangs on such details.
"""

import argparse
import json
import os
import struct
import sys

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U8": np.uint8}
ACTIVATIONS = {
    "identity": lambda x: x,
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
    "silu": lambda x: x / (1.0 + np.exp(-x)),
}

# Keywords for gymnasium.make by environment family, so that the original
# observes what saferl's task observes.
DEFAULT_MAKE = {"Ant": {"include_cfrc_ext_in_observation": False}}


def read_safetensors(path):
    """The safetensors format: an 8-byte little-endian header length, a JSON
    header of name -> dtype, shape, byte offsets, then the raw data."""
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    body = memoryview(data)[8 + n :]
    tensors = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        start, end = info["data_offsets"]
        dtype = DTYPES[info["dtype"]]
        tensors[name] = np.frombuffer(body[start:end], dtype=dtype).reshape(info["shape"])
    return tensors


def write_safetensors(path, tensors):
    """The same format written: header length, JSON header, raw f32 data."""
    header, chunks, offset = {"__metadata__": {"format": "pt"}}, [], 0
    for name, array in tensors.items():
        data = np.ascontiguousarray(array, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(array.shape), "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    head = json.dumps(header, separators=(",", ":")).encode()
    head += b" " * (-len(head) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(head)) + head + b"".join(chunks))


def write_policy_checkpoint(meta, tensors, out):
    """A checkpoint folder holding only the policy network (`meta["policy_net"]`):
    what `saferl eval` and this script need, without critics, optimiser
    state or the resume point."""
    net = meta["policy_net"]
    meta = dict(meta, nets={net: meta["nets"][net]})
    meta.pop("model_sha3_256", None)
    meta.pop("resume", None)
    layers = len(meta["nets"][net]["sizes"]) - 1
    keep = {f"{net}.{i}.{part}": tensors[f"{net}.{i}.{part}"] for i in range(layers) for part in ("weight", "bias")}
    os.makedirs(out, exist_ok=True)
    write_safetensors(os.path.join(out, "model.safetensors"), keep)
    with open(os.path.join(out, "checkpoint.json"), "w") as f:
        json.dump(meta, f, indent=1)


class Policy:
    def __init__(self, checkpoint):
        with open(os.path.join(checkpoint, "checkpoint.json")) as f:
            self.meta = json.load(f)
        tensors = read_safetensors(os.path.join(checkpoint, "model.safetensors"))
        name = self.meta["policy_net"]
        spec = self.meta["nets"][name]
        self.hidden = ACTIVATIONS[spec["hidden"]]
        self.output = ACTIVATIONS[spec["output"]]
        self.layers = [
            (tensors[f"{name}.{i}.weight"].astype(np.float64), tensors[f"{name}.{i}.bias"].astype(np.float64))
            for i in range(len(spec["sizes"]) - 1)
        ]
        self.head = self.meta["policy_head"]
        env = self.meta["env"]
        self.low = np.array(env["act_low"], dtype=np.float64)
        self.high = np.array(env["act_high"], dtype=np.float64)
        self.obs_dim, self.act_dim = env["obs_dim"], env["act_dim"]

    def __call__(self, obs):
        x = np.asarray(obs, dtype=np.float64)
        for i, (w, b) in enumerate(self.layers):
            x = w @ x + b
            x = self.output(x) if i == len(self.layers) - 1 else self.hidden(x)
        if "SquashedGaussian" in self.head:
            unit = np.tanh(x[: self.act_dim])
        else:
            unit = np.clip(x[: self.act_dim], -1.0, 1.0)
        # saferl's scale_action: [-1, 1] onto the action bounds.
        return self.low + 0.5 * (unit + 1.0) * (self.high - self.low)


def run_episodes(env, act, episodes, seed):
    """Episodes of `act` (observation -> action) from seeds seed, seed + 1, ...:
    their returns and lengths."""
    returns, lengths = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        total, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.asarray(act(obs)).astype(env.action_space.dtype))
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(steps)
    return returns, lengths


def set_mujoco_options(env, items):
    """MuJoCo variants of the original, each KEY=VALUE: cone=pyramidal|elliptic,
    integrator=euler|rk4|implicit|implicitfast, noslip=N (no-slip iterations),
    solref=TIMECONST,DAMPRATIO (every geom's contact), impratio=R. Returns what
    was set, for the JSON."""
    import mujoco

    model = env.unwrapped.model
    choices = {
        "cone": {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC},
        "integrator": {
            "euler": mujoco.mjtIntegrator.mjINT_EULER,
            "rk4": mujoco.mjtIntegrator.mjINT_RK4,
            "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
            "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
        },
    }
    done = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"--mujoco takes KEY=VALUE, got {item!r}")
        if key in choices:
            if value not in choices[key]:
                sys.exit(f"--mujoco {key}: {value!r} is not one of {', '.join(choices[key])}")
            setattr(model.opt, key, choices[key][value])
        elif key == "noslip":
            model.opt.noslip_iterations = int(value)
        elif key == "impratio":
            model.opt.impratio = float(value)
        elif key == "solref":
            timeconst, dampratio = (float(x) for x in value.split(","))
            model.geom_solref[:] = [timeconst, dampratio]
        else:
            sys.exit(f"--mujoco: unknown key {key!r} (cone, integrator, noslip, impratio, solref)")
        done[key] = value
    return done


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("gym_id")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    ap.add_argument("--make", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--mujoco", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()

    import gymnasium as gym

    policy = Policy(args.checkpoint)
    kwargs = dict(DEFAULT_MAKE.get(args.gym_id.split("-")[0], {}))
    for item in args.make:
        key, sep, value = item.partition("=")
        if not sep:
            sys.exit(f"--make takes KEY=VALUE, got {item!r}")
        try:
            kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key] = value
    env = gym.make(args.gym_id, **kwargs)
    obs_dim = env.observation_space.shape[0]
    if obs_dim != policy.obs_dim:
        sys.exit(f"{args.gym_id} observes {obs_dim} numbers, the policy {policy.obs_dim}")
    variant = set_mujoco_options(env, args.mujoco)
    returns, lengths = run_episodes(env, policy, args.episodes, args.seed)
    out = {
        "checkpoint": os.path.abspath(args.checkpoint),
        "gym_id": args.gym_id,
        "saferl_env": policy.meta["env"]["name"],
        "env_steps": policy.meta["env_steps"],
        "episodes": args.episodes,
        "make": kwargs,
        "mujoco": variant,
        "returns": returns,
        "lengths": lengths,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
    }
    text = json.dumps(out)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
