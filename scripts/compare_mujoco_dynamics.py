#!/usr/bin/env python3
"""Dynamics fidelity of saferl's rapier locomotion bodies against MuJoCo.

Drives Gymnasium's MuJoCo model (Hopper-v5, Walker2d-v5, HalfCheetah-v5,
Ant-v5; no reset noise) and saferl's `dynamics` example (envs/examples/dynamics.rs)
with the same states and controls and compares the states they reach:

- first: one step from the initial pose at rest, zero and full controls per
  joint (accelerations before any contact);
- rollout: open-loop action sequences from the initial pose (zero,
  constant, sinusoidal hopping patterns, uniform random), per-step errors and
  the step where the trajectories part;
- onestep: many states visited by MuJoCo under random and periodic actions
  (set in both simulators), one random control each, the next states
  compared per DoF: error RMS relative to MuJoCo's own velocity change,
  signed bias, split by whether MuJoCo has a floor contact; the same for
  states lifted 1 m into the air (no contact: mass, inertia, gear, damping,
  armature and the integrator alone);
- with `--policy CHECKPOINT`, onestep samples the states MuJoCo visits
  under a saferl policy instead, each stepped with the policy's action: the
  errors a transferred policy meets;
- closed-loop (needs `--policy`): the policy run in both simulators from
  the same starts, each on its own states: healthy steps, distance, and the
  step where the root poses part;
- impact: the initial pose dropped onto the floor (from 1 mm short of
  MuJoCo's first contact, i.e. of the pair margin, falling at 0.5, 1 and
  2 m/s, zero control), the root's vertical velocity
  over the next steps: how fast each simulator's contact stops a landing.

Usage:
  compare_mujoco_dynamics.py [--env hopper] [--bin PATH] [--n 2000]
      [--seed 0] [--json OUT] [--only first rollout onestep closed-loop impact]
      [--dump-onestep FILE] [--policy CHECKPOINT]

PATH defaults to $CARGO_TARGET_DIR/release/examples/dynamics (build it with
`cargo build --release -p saferl-envs --example dynamics`). `--dump-onestep`
writes the sampled states, controls and MuJoCo's next states as JSON (what a
Rust test can pin).
"""

import argparse
import json
import os
import subprocess
import sys

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

GYM_IDS = {
    "hopper": "Hopper-v5",
    "walker2d": "Walker2d-v5",
    "half-cheetah": "HalfCheetah-v5",
    "ant": "Ant-v5",
}
# gymnasium.make keywords: saferl's ant observes the 27 numbers without contact forces.
MAKE = {"ant": {"include_cfrc_ext_in_observation": False}}


class Mujoco:
    """Gymnasium's model and data, stepped the way `do_simulation` does."""

    def __init__(self, name):
        import gymnasium as gym
        import mujoco

        self.mujoco = mujoco
        self.name = name
        env = gym.make(GYM_IDS[name], reset_noise_scale=0.0, **MAKE.get(name, {})).unwrapped
        env.reset(seed=0)
        self.env = env
        self.model, self.data = env.model, env.data
        self.frame_skip = env.frame_skip
        self.init_qpos = env.init_qpos.copy()
        self.init_qvel = env.init_qvel.copy()
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        self.floor = 0  # geom 0 is the floor in these models
        # The root's height in qpos and its vertical velocity in qvel: the
        # planar bodies' rootz slide (index 1), the ant's free joint (z, 2).
        self.zq = self.zv = 2 if name == "ant" else 1

    def set_state(self, qpos, qvel):
        m = self.mujoco
        m.mj_resetData(self.model, self.data)
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        m.mj_forward(self.model, self.data)

    def step(self, ctrl):
        self.data.ctrl[:] = ctrl
        self.mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        return self.state()

    def state(self):
        return np.concatenate([self.data.qpos, self.data.qvel]).copy()

    def contacts(self):
        """Bodies touching the floor now (contacts with dist < 0)."""
        out = set()
        for c in self.data.contact[: self.data.ncon]:
            if c.dist < 0:
                other = c.geom2 if c.geom1 == self.floor else c.geom1
                out.add(int(self.model.geom_bodyid[other]))
        return out

    def in_contact(self):
        return self.data.ncon > 0


class Rapier:
    """The `dynamics` example as a subprocess, one batch of commands per call."""

    def __init__(self, name, binary, env=None):
        """`env`: extra environment variables (the example's overrides)."""
        self.name, self.binary = name, binary
        self.env = None if env is None else {**os.environ, **env}

    def run(self, commands):
        text = "\n".join(commands) + "\n"
        res = subprocess.run(
            [self.binary, self.name], input=text, capture_output=True, text=True, env=self.env
        )
        if res.returncode != 0:
            sys.exit(f"{self.binary} failed:\n{res.stderr}")
        return np.array(
            [[float(x) for x in line.split()] for line in res.stdout.splitlines()]
        )


class RapierSession:
    """The `dynamics` example driven one step at a time (closed loop: the
    next control depends on the state it prints)."""

    def __init__(self, rapier):
        self.proc = subprocess.Popen(
            [rapier.binary, rapier.name], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, bufsize=1, env=rapier.env,
        )

    def set_state(self, q, v):
        self.proc.stdin.write("S " + fmt(np.concatenate([q, v])) + "\n")

    def step(self, ctrl):
        self.proc.stdin.write("A " + fmt(ctrl) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            sys.exit(f"{self.proc.args[0]} stopped")
        return np.array([float(x) for x in line.split()])

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def fmt(v):
    return " ".join(repr(float(x)) for x in v)


def patterns(nu, steps, rng, dt):
    """Open-loop action sequences: name -> (steps, nu) array."""
    t = np.arange(steps) * dt
    out = {"zero": np.zeros((steps, nu))}
    const = np.tile(np.resize([0.5, -0.5, 0.3], nu), (steps, 1))
    out["constant"] = const
    # A hopping pattern: thigh and leg in antiphase at 2 Hz, foot following.
    for hz in (1.0, 2.0, 4.0):
        phase = 2 * np.pi * hz * t
        a = np.zeros((steps, nu))
        for j in range(nu):
            a[:, j] = np.sin(phase + j * 2 * np.pi / 3) * (0.8 if j % 3 != 2 else 0.5)
        out[f"sine-{hz:g}Hz"] = a
    out["random"] = rng.uniform(-1, 1, (steps, nu))
    return out


def first_step(mj, rp):
    """One step from the initial pose at rest: velocity reached per DoF."""
    nu = mj.nu
    ctrls = [("zero", np.zeros(nu))]
    for j in range(nu):
        for s in (1.0, -1.0):
            c = np.zeros(nu)
            c[j] = s
            ctrls.append((f"u{j}={s:+g}", c))
    q0, v0 = mj.init_qpos, mj.init_qvel
    cmds = []
    for _, c in ctrls:
        cmds += [f"S {fmt(q0)} {fmt(v0)}", f"A {fmt(c)}"]
    r = rp.run(cmds)
    rows = []
    for (label, c), rs in zip(ctrls, r):
        mj.set_state(q0, v0)
        m = mj.step(c)
        nq = mj.nq
        rows.append(
            {
                "ctrl": label,
                "mujoco_qvel": m[nq:].round(5).tolist(),
                "rapier_qvel": rs[nq:].round(5).tolist(),
                "max_abs_qvel_err": float(np.abs(rs[nq:] - m[nq:]).max()),
            }
        )
    return rows


def touchdown_height(mj):
    """How far the initial pose can be lowered before MuJoCo reports a floor
    contact (within the pair's margin; bisection on its contacts)."""
    lo, hi = -2.0, 2.0  # rootz offsets: lo touches, hi does not
    q, v = mj.init_qpos.copy(), np.zeros(mj.nv)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        q[mj.zq] = mj.init_qpos[mj.zq] + mid
        mj.set_state(q, v)
        lo, hi = (lo, mid) if mj.data.ncon == 0 else (mid, hi)
    return hi


def impacts(mj, rp, speeds=(0.5, 1.0, 2.0), steps=6):
    """rootz velocity after each of `steps` zero-control steps, dropped at
    each speed from 1 mm short of MuJoCo's first contact."""
    offset = touchdown_height(mj) + 1e-3
    q, zero = mj.init_qpos.copy(), np.zeros(mj.nu)
    q[mj.zq] += offset
    out = {}
    for speed in speeds:
        v = np.zeros(mj.nv)
        v[mj.zv] = -speed
        mj.set_state(q, v)
        mujoco = [float(mj.step(zero)[mj.nq + mj.zv]) for _ in range(steps)]
        cmds = [f"S {fmt(q)} {fmt(v)}"] + [f"A {fmt(zero)}"] * steps
        rapier = rp.run(cmds)[:, mj.nq + mj.zv].tolist()
        out[f"{speed:g}"] = {"mujoco_vz": mujoco, "rapier_vz": rapier}
    return {"rootz_offset": float(offset), "by_speed": out}


def rollouts(mj, rp, steps, rng):
    dt = mj.model.opt.timestep * mj.frame_skip
    out = {}
    nq = mj.nq
    for label, acts in patterns(mj.nu, steps, rng, dt).items():
        mj.set_state(mj.init_qpos, mj.init_qvel)
        ms, contact = [], []
        for a in acts:
            ms.append(mj.step(a))
            contact.append(mj.in_contact())
        ms = np.array(ms)
        cmds = [f"S {fmt(mj.init_qpos)} {fmt(mj.init_qvel)}"]
        cmds += [f"A {fmt(a)}" for a in acts]
        rs = rp.run(cmds)
        err = np.abs(rs[:, :nq] - ms[:, :nq])
        # Parted: the first step where a coordinate (x excluded) is 0.05 off.
        parted = np.nonzero(err[:, 1:].max(axis=1) > 0.05)[0]
        first_contact = next((i for i, c in enumerate(contact) if c), None)
        checkpoints = {}
        for k in (10, 25, 50, 100, 200, 300):
            if k <= steps:
                checkpoints[k] = {
                    "mujoco_qpos": ms[k - 1, :nq].round(3).tolist(),
                    "rapier_qpos": rs[k - 1, :nq].round(3).tolist(),
                }
        out[label] = {
            "parted_at_step": int(parted[0]) + 1 if len(parted) else None,
            "mujoco_first_contact_step": None
            if first_contact is None
            else first_contact + 1,
            "max_err_qpos_first_50": err[:50].max(axis=0).round(4).tolist(),
            "checkpoints": checkpoints,
        }
    return out


def sample_states(mj, n, rng, max_len=300):
    """States MuJoCo visits under random and periodic open-loop actions from
    noisy initial poses, restarting when the body has fallen (torso low or
    steeply tilted)."""
    dt = mj.model.opt.timestep * mj.frame_skip
    states = []
    episode = 0
    while len(states) < n:
        q = mj.init_qpos + rng.uniform(-0.05, 0.05, mj.nq)
        v = mj.init_qvel + rng.uniform(-0.5, 0.5, mj.nv)
        mj.set_state(q, v)
        kind = episode % 3
        hz = rng.uniform(0.5, 4.0)
        amp = rng.uniform(0.3, 1.0)
        phases = rng.uniform(0, 2 * np.pi, mj.nu)
        for t in range(max_len):
            if kind == 0:
                a = rng.uniform(-1, 1, mj.nu)
            else:
                a = amp * np.sin(2 * np.pi * hz * t * dt + phases)
                if kind == 2:
                    a = a + rng.normal(0, 0.3, mj.nu)
            s = mj.step(np.clip(a, -1, 1))
            # Keep roughly one state in four to decorrelate.
            if rng.random() < 0.25:
                states.append(s)
            if fallen(mj, s):
                break
        episode += 1
    return np.array(states[:n])


def fallen(mj, s):
    """Lying on the floor (hopper, walker), on its back (cheetah), or out of
    Ant-v5's healthy height range."""
    if mj.name == "ant":
        return not 0.2 <= s[2] <= 1.0
    z, angle = s[1], s[2]
    if mj.name == "half-cheetah":
        return abs(angle) > 2.5
    return z < 0.6 or abs(angle) > 1.2


def policy_states(mj, policy, n, rng, max_len=1000):
    """States MuJoCo visits under a saferl policy (deterministic, v5's reset
    noise of 5e-3), with the action it takes in each: the distribution a
    transferred policy meets."""
    states, actions = [], []
    while len(states) < n:
        q = mj.init_qpos + rng.uniform(-5e-3, 5e-3, mj.nq)
        v = mj.init_qvel + rng.uniform(-5e-3, 5e-3, mj.nv)
        mj.set_state(q, v)
        for _ in range(max_len):
            a = np.clip(policy(mj.env._get_obs()), -1, 1)
            s = mj.state()
            if rng.random() < 0.25:
                states.append(s)
                actions.append(a)
            s = mj.step(a)
            if fallen(mj, s) or not getattr(mj.env, "is_healthy", True):
                break
    return np.array(states[:n]), np.array(actions[:n])


def closed_loop(mj, rp, policy, episodes, rng, max_len=1000, action_noise=0.0):
    """The policy in both simulators from the same start (v5's reset noise),
    each acting on its own states: how long each keeps it healthy, how far
    it goes, and the step where the root poses part (any of the root's
    position coordinates 0.05 apart). MuJoCo's env judges health for both.
    `action_noise`: Gaussian noise of this scale on every action (the same
    draws on both sides), to see how robust the policy is in each."""
    out = []
    root = slice(0, 3)  # x, z, pitch (planar); x, y, z (the ant)
    for _ in range(episodes):
        q0 = mj.init_qpos + rng.uniform(-5e-3, 5e-3, mj.nq)
        v0 = mj.init_qvel + rng.uniform(-5e-3, 5e-3, mj.nv)
        runs = {}
        noise = rng.normal(0.0, action_noise, (max_len, mj.nu))
        for side in ("mujoco", "rapier"):
            mj.set_state(q0, v0)
            session = None
            if side == "rapier":
                session = RapierSession(rp)
                session.set_state(q0, v0)
            path = [np.concatenate([q0, v0])]
            for t in range(max_len):
                a = np.clip(policy(mj.env._get_obs()) + noise[t], -1, 1)
                if side == "mujoco":
                    s = mj.step(a)
                else:
                    s = session.step(a)
                    mj.set_state(s[: mj.nq], s[mj.nq :])
                path.append(s)
                if fallen(mj, s) or not getattr(mj.env, "is_healthy", True):
                    break
            if session:
                session.close()
            runs[side] = np.array(path)
        n = min(len(runs["mujoco"]), len(runs["rapier"]))
        gap = np.abs(runs["mujoco"][:n, root] - runs["rapier"][:n, root]).max(axis=1)
        parted = np.nonzero(gap > 0.05)[0]
        out.append(
            {
                "mujoco_steps": len(runs["mujoco"]) - 1,
                "rapier_steps": len(runs["rapier"]) - 1,
                "mujoco_distance": round(float(runs["mujoco"][-1, 0] - q0[0]), 3),
                "rapier_distance": round(float(runs["rapier"][-1, 0] - q0[0]), 3),
                "parted_at_step": int(parted[0]) if len(parted) else None,
            }
        )
    return out


def one_step(mj, rp, states, rng, lift=0.0, ctrls=None):
    nq = mj.nq
    if ctrls is None:
        ctrls = rng.uniform(-1, 1, (len(states), mj.nu))
    before, after_mj, contact = [], [], []
    cmds = []
    for s, c in zip(states, ctrls):
        q, v = s[:nq].copy(), s[nq:].copy()
        q[mj.zq] += lift
        mj.set_state(q, v)
        contact.append(mj.in_contact())
        after_mj.append(mj.step(c))
        before.append(np.concatenate([q, v]))
        cmds += [f"S {fmt(q)} {fmt(v)}", f"A {fmt(c)}"]
    after_rp = rp.run(cmds)
    before, after_mj = np.array(before), np.array(after_mj)
    contact = np.array(contact)
    return before, ctrls, after_mj, after_rp, contact


LIMIT_MARGIN = 0.05


def clear_of_limits(mj, states):
    """Rows whose limited hinges all sit LIMIT_MARGIN inside their ranges."""
    m = mj.model
    ok = np.ones(len(states), dtype=bool)
    for j in range(m.njnt):
        if not m.jnt_limited[j]:
            continue
        q = states[:, m.jnt_qposadr[j]]
        lo, hi = m.jnt_range[j]
        ok &= (q > lo + LIMIT_MARGIN) & (q < hi - LIMIT_MARGIN)
    return ok


def summarise(before, after_mj, after_rp, mask, nq, names, dof_qpos=None):
    """Per DoF: MuJoCo's velocity change, rapier's error and its bias; the
    position error where a DoF has one coordinate (`dof_qpos[i]`, its qpos
    index, None for a free joint's rotation; default: the same index)."""
    if mask.sum() == 0:
        return None
    dv_mj = after_mj[mask, nq:] - before[mask, nq:]
    err_v = after_rp[mask, nq:] - after_mj[mask, nq:]
    err_q = after_rp[mask, :nq] - after_mj[mask, :nq]
    if dof_qpos is None:
        dof_qpos = list(range(len(names)))
    rms = lambda x: np.sqrt((x**2).mean(axis=0))  # noqa: E731
    out = {"n": int(mask.sum()), "dof": {}}
    for i, name in enumerate(names):
        out["dof"][name] = {
            "dv_rms_mujoco": round(float(rms(dv_mj)[i]), 4),
            "qvel_err_rms": round(float(rms(err_v)[i]), 4),
            "qvel_err_rel": round(float(rms(err_v)[i] / max(rms(dv_mj)[i], 1e-9)), 3),
            "qvel_err_bias": round(float(err_v[:, i].mean()), 4),
            "qpos_err_rms": None if dof_qpos[i] is None else round(float(rms(err_q)[dof_qpos[i]]), 5),
        }
    out["qvel_err_rel_mean"] = round(
        float(np.mean([d["qvel_err_rel"] for d in out["dof"].values()])), 3
    )
    return out


def dof_names(mj):
    """One name per velocity DoF and its qpos index (None for rotations of a
    free joint, whose position is a quaternion)."""
    m = mj.model
    names, qpos = [], []
    for j in range(m.njnt):
        name, adr = m.joint(j).name or "root", int(m.jnt_qposadr[j])
        if m.jnt_type[j] == 0:  # free: x y z, then angular velocity
            names += [f"{name}_{a}" for a in ("x", "y", "z", "wx", "wy", "wz")]
            qpos += [adr, adr + 1, adr + 2, None, None, None]
        else:
            names.append(name)
            qpos.append(adr)
    return names, qpos


def print_summary(title, s):
    if s is None:
        print(f"  {title}: no samples")
        return
    print(f"  {title} (n={s['n']}, mean relative qvel error {s['qvel_err_rel_mean']}):")
    print(f"    {'dof':<18}{'dv rms':>9}{'err rms':>9}{'rel':>7}{'bias':>9}{'qpos err':>10}")
    for name, d in s["dof"].items():
        print(
            f"    {name:<18}{d['dv_rms_mujoco']:>9.4f}{d['qvel_err_rms']:>9.4f}"
            f"{d['qvel_err_rel']:>7.3f}{d['qvel_err_bias']:>9.4f}"
            + ("" if d["qpos_err_rms"] is None else f"{d['qpos_err_rms']:>10.5f}")
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="hopper", choices=sorted(GYM_IDS))
    ap.add_argument("--bin", default=None)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--only", nargs="*", default=["first", "rollout", "onestep"])
    ap.add_argument("--dump-onestep", default=None)
    ap.add_argument("--episodes", type=int, default=10, help="closed-loop episodes")
    ap.add_argument("--action-noise", type=float, default=0.0, help="closed-loop: N(0, s) on every action")
    ap.add_argument(
        "--policy",
        default=None,
        help="a saferl checkpoint: onestep samples the states MuJoCo visits under it, with its actions",
    )
    ap.add_argument(
        "--no-stiffness",
        action="store_true",
        help="zero every joint spring in both simulators (SAFERL_NO_STIFFNESS=1): isolates the springs",
    )
    ap.add_argument(
        "--mujoco-integrator",
        choices=["euler", "rk4", "implicit", "implicitfast"],
        help="step MuJoCo with this integrator instead of the model's (ant.xml: RK4): how much of a "
        "difference is the integrator's",
    )
    ap.add_argument(
        "--mujoco-cone",
        choices=["pyramidal", "elliptic"],
        help="MuJoCo's friction cone (the v5 models: pyramidal, whose edges MuJoCo regularises by "
        "2 mu^2 R each: with the hopper's foot friction 2 the contact is ten times softer along its "
        "normal than an elliptic cone's)",
    )
    args = ap.parse_args()

    binary = args.bin or os.path.join(
        os.environ.get("CARGO_TARGET_DIR", "target"), "release", "examples", "dynamics"
    )
    mj = Mujoco(args.env)
    rp = Rapier(args.env, binary, {"SAFERL_NO_STIFFNESS": "1"} if args.no_stiffness else None)
    if args.no_stiffness:
        mj.model.jnt_stiffness[:] = 0
    if args.mujoco_integrator:
        mj.model.opt.integrator = ["euler", "rk4", "implicit", "implicitfast"].index(args.mujoco_integrator)
    if args.mujoco_cone:
        mj.model.opt.cone = ["pyramidal", "elliptic"].index(args.mujoco_cone)
    rng = np.random.default_rng(args.seed)
    names, dof_qpos = dof_names(mj)
    report = {
        "env": args.env,
        "gym_id": GYM_IDS[args.env],
        "mujoco_integrator": int(mj.model.opt.integrator),
        "mujoco_cone": int(mj.model.opt.cone),
    }

    if "first" in args.only:
        rows = first_step(mj, rp)
        report["first_step"] = rows
        print(f"{args.env}: one step from the initial pose at rest (qvel reached)")
        for r in rows:
            print(f"  {r['ctrl']:<8} max |err| {r['max_abs_qvel_err']:.4f}")
            print(f"    mujoco {r['mujoco_qvel']}")
            print(f"    rapier {r['rapier_qvel']}")

    if "rollout" in args.only:
        ro = rollouts(mj, rp, args.steps, rng)
        report["rollouts"] = ro
        print(f"{args.env}: open-loop rollouts from the initial pose ({args.steps} steps)")
        for label, r in ro.items():
            print(
                f"  {label:<10} parted (0.05) at step {r['parted_at_step']}, "
                f"MuJoCo's first contact at step {r['mujoco_first_contact_step']}"
            )
            for k, c in r["checkpoints"].items():
                print(f"    step {k:>3}: mujoco {c['mujoco_qpos'][:3]} rapier {c['rapier_qpos'][:3]}")

    if "onestep" in args.only:
        if args.policy:
            sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
            from transfer import Policy

            states, actions = policy_states(mj, Policy(args.policy), args.n, rng)
            report["policy"] = os.path.abspath(args.policy)
        else:
            states, actions = sample_states(mj, args.n, rng), None
        before, ctrls, a_mj, a_rp, contact = one_step(mj, rp, states, rng, ctrls=actions)
        nq = mj.nq
        report["onestep"] = {
            "contact": summarise(before, a_mj, a_rp, contact, nq, names, dof_qpos),
            "no_contact": summarise(before, a_mj, a_rp, ~contact, nq, names, dof_qpos),
        }
        print(f"{args.env}: one step from {len(states)} visited states, random controls")
        print_summary("floor contact", report["onestep"]["contact"])
        print_summary("no floor contact", report["onestep"]["no_contact"])
        lb, _, la_mj, la_rp, lcontact = one_step(mj, rp, states, rng, lift=1.0)
        report["onestep_lifted"] = summarise(lb, la_mj, la_rp, ~lcontact, nq, names, dof_qpos)
        print_summary("lifted 1 m (in the air)", report["onestep_lifted"])
        # In the air with every hinge clear of its range (before and after
        # MuJoCo's step): no constraint at all, so what is left is mass,
        # inertia, gear, damping, armature, springs and the integrator.
        clear = ~lcontact & clear_of_limits(mj, lb) & clear_of_limits(mj, la_mj)
        report["onestep_lifted_clear"] = summarise(lb, la_mj, la_rp, clear, nq, names, dof_qpos)
        print_summary(f"lifted, every hinge {LIMIT_MARGIN} rad clear of its range",
                      report["onestep_lifted_clear"])
        if args.dump_onestep:
            with open(args.dump_onestep, "w") as f:
                json.dump(
                    {
                        "env": args.env,
                        "before": before.tolist(),
                        "ctrl": ctrls.tolist(),
                        "mujoco_after": a_mj.tolist(),
                        "rapier_after": a_rp.tolist(),
                        "contact": contact.tolist(),
                    },
                    f,
                )

    if "closed-loop" in args.only:
        if not args.policy:
            sys.exit("--only closed-loop needs --policy CHECKPOINT")
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from transfer import Policy

        eps = closed_loop(mj, rp, Policy(args.policy), args.episodes, rng, action_noise=args.action_noise)
        report["closed_loop"] = {
            "policy": os.path.abspath(args.policy),
            "action_noise": args.action_noise,
            "episodes": eps,
        }
        print(f"{args.env}: the policy in both simulators from the same starts")
        for e in eps:
            print(
                f"  healthy steps mujoco {e['mujoco_steps']:>4} rapier {e['rapier_steps']:>4}, "
                f"distance {e['mujoco_distance']:>7} / {e['rapier_distance']:>7} m, "
                f"root poses part at step {e['parted_at_step']}"
            )

    if "impact" in args.only:
        report["impact"] = impacts(mj, rp)
        print(f"{args.env}: dropped onto the floor, rootz velocity after each step")
        for speed, r in report["impact"]["by_speed"].items():
            print(f"  {speed} m/s  mujoco {np.round(r['mujoco_vz'], 3).tolist()}")
            print(f"  {' ' * len(speed)}      rapier {np.round(r['rapier_vz'], 3).tolist()}")

    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
