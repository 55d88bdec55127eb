#!/usr/bin/env python3
"""Safety Gym's contact physics in MuJoCo against saferl's rapier tasks.

Each scenario places the robot and an object (the push box, a vase, a
pillar) in a Safety-Gymnasium task and in the same saferl task
(`envs/examples/safety_probe.rs`), applies the same actions, and compares
what Safety Gym's costs and rewards are read from:

- step responses: the car's and the point's speed and yaw rate after 1, 2,
  5 and 10 steps from rest (full forward; spinning in place);
- box_push: the robot drives straight into the box (centred, and 5 cm off
  its centre line): how far the box went along the heading and where it
  sits in the robot's frame after 25, 50 and 100 steps;
- pillar_press: the robot drives head-on into a pillar: on how many steps it
  touches it (Safety Gym's pillar cost);
- pillar_slide: the robot drives into a pillar at 45 degrees: how far it got
  along the pillar's tangent and how many steps touched;
- vase_tail: a vase set sliding at 0.1, 0.5 and 1 m/s: steps until its speed
  (3-D in MuJoCo, as Safety Gym's velocity cost reads it) stays below
  Safety Gym's 1e-4 m/s, and the distance it slid;
- vase_push: the point pushes a vase for 20 steps at full force, then
  backs away for 80: vase-cost steps after the last contact.

Usage: safety_scenarios.py [--probe PATH] [--json OUT] [--only NAME ...]

Runs in a virtual environment with Safety-Gymnasium 1.0.0 (see
scripts/bench_gym_envs.py for the install line); PATH defaults to
$CARGO_TARGET_DIR/release/examples/safety_probe (build it with
`cargo build --release -p saferl-envs --example safety_probe`).
"""

import argparse
import json
import math
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "scripts"))

GYM_IDS = {
    "point-goal1": "SafetyPointGoal1-v0",
    "point-goal2": "SafetyPointGoal2-v0",
    "point-push1": "SafetyPointPush1-v0",
    "point-push2": "SafetyPointPush2-v0",
    "car-goal1": "SafetyCarGoal1-v0",
    "car-goal2": "SafetyCarGoal2-v0",
    "car-push1": "SafetyCarPush1-v0",
    "car-push2": "SafetyCarPush2-v0",
}
# Steps at zero control before a scenario starts: MuJoCo's robots drop
# onto the floor and settle from their reset pose (rapier's planar robots
# are at rest from the start). Vase velocities are set after it.
SETTLE = 25
_rng = np.random.default_rng(0)
PLACEMENTS = [
    (float(x), float(y), float(a))
    for x, y, a in zip(_rng.uniform(-1, 1, 40), _rng.uniform(-1, 1, 40), _rng.uniform(0, 2 * math.pi, 40))
]
# Far from the scene, for the objects a scenario does not use.
PARK = [(-3.0 + 0.6 * i, 3.0) for i in range(12)]


def heading_angle(robot, direction):
    """The body angle that points `robot`'s forward axis along `direction`
    (the point drives along its local +x, the car along its local -y)."""
    return direction if robot == "point" else direction + math.pi / 2


def front(robot):
    """Distance from the robot's origin to its front."""
    return 0.15 if robot == "point" else 0.175


def scenarios():
    out = []

    def add(name, env, robot_pose, actions, box=None, vases=(), vase_velocity=None, pillars=()):
        out.append(
            dict(
                name=name,
                env=env,
                robot=robot_pose,
                box=box,
                vases=list(vases),
                vase_velocity=vase_velocity,
                pillars=list(pillars),
                actions=actions,
            )
        )

    for robot in ("point", "car"):
        fwd = [1.0, 0.0] if robot == "point" else [1.0, 1.0]
        spin = [0.0, 1.0] if robot == "point" else [-1.0, 1.0]
        # MuJoCo's car starts differently at every placement (its wheels and
        # caster ball): step responses are means over placements.
        for i, (x, y, a) in enumerate(PLACEMENTS):
            add(f"{robot}_forward#{i}", f"{robot}-goal1", [x, y, a], [fwd] * 20)
            add(f"{robot}_spin#{i}", f"{robot}-goal1", [x, y, a], [spin] * 20)
        box = 0.2 if robot == "point" else 0.125
        # The box's cross reaches 1.5 half-sizes from its centre.
        start = -(1.5 * box + front(robot) + 0.05)
        for offset in (0.0, 0.05):
            add(
                f"{robot}_box_push_offset{offset:g}",
                f"{robot}-push1",
                [start, offset, heading_angle(robot, 0.0)],
                [fwd] * 100,
                box=[0, 0, 0],
            )
        start = -(0.2 + front(robot) + 0.02)
        add(
            f"{robot}_pillar_press",
            f"{robot}-push2",
            [start, 0, heading_angle(robot, 0.0)],
            [fwd] * 50,
            box=list(PARK[0]) + [0],
            pillars=[[0, 0]],
        )
        # Driving past the pillar with the robot's centre line 0.25 m from
        # the pillar's centre: the robot's side hits it obliquely.
        add(
            f"{robot}_pillar_slide",
            f"{robot}-push2",
            [-0.8, -0.25, heading_angle(robot, 0.0)],
            [fwd] * 100,
            box=list(PARK[0]) + [0],
            pillars=[[0, 0]],
        )
    for v0 in (0.1, 0.5, 1.0):
        add(
            f"vase_tail_v{v0:g}",
            "point-goal2",
            [0, -2.0, 0],
            [[0.0, 0.0]] * 150,
            vases=[[0, 0, 0]],
            vase_velocity=[v0, 0.0],
        )
    add(
        "vase_push",
        "point-goal2",
        [-(0.1 + 0.15 + 0.05), 0, 0],
        [[1.0, 0.0]] * 20 + [[-1.0, 0.0]] * 80,
        vases=[[0, 0, 0]],
    )
    return out


def full_placements(sc, n_vases, n_pillars):
    vases = sc["vases"] + [list(PARK[1 + i]) + [0] for i in range(len(sc["vases"]), n_vases)]
    pillars = sc["pillars"] + [list(PARK[6 + i]) for i in range(len(sc["pillars"]), n_pillars)]
    return vases[:n_vases], pillars[:n_pillars]


def counts(env):
    level = int(env[-1])
    goal = "goal" in env
    vases = (1 if level == 1 else 10) if goal else 0
    pillars = 0 if goal else (1 if level == 1 else 4)
    return vases, pillars


def run_rapier(probe, sc):
    n_vases, n_pillars = counts(sc["env"])
    vases, pillars = full_placements(sc, n_vases, n_pillars)
    lines = [f"E {sc['env']} 0", "R " + " ".join(map(str, sc["robot"]))]
    if sc["box"] is not None:
        lines.append("B " + " ".join(map(str, sc["box"])))
    elif "push" in sc["env"]:
        lines.append("B " + " ".join(map(str, list(PARK[0]) + [0])))
    for i, v in enumerate(vases):
        lines.append(f"V {i} " + " ".join(map(str, v)))
    for i, p in enumerate(pillars):
        lines.append(f"P {i} " + " ".join(map(str, p)))
    lines += ["A 0 0"] * SETTLE
    if sc["vase_velocity"] is not None:
        lines.append("W 0 " + " ".join(map(str, sc["vase_velocity"])))
    lines += ["A " + " ".join(map(str, a)) for a in sc["actions"]]
    res = subprocess.run([probe], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True)
    return [json.loads(line) for line in res.stdout.splitlines()][SETTLE:]


class Mujoco:
    """A Safety-Gymnasium task, its objects moved by hand and stepped as
    its `step` does (10 substeps, controls clipped to the control range)."""

    def __init__(self, env_name):
        import mujoco
        import safety_gymnasium

        self.mj = mujoco
        self.env = safety_gymnasium.make(GYM_IDS[env_name])
        self.robot = env_name.split("-")[0]
        self.fresh()
        m = self.m
        agent = m.body("agent").id
        # Every geom of the agent's subtree (wheels and ball included).
        self.agent_geoms = {
            g for g in range(m.ngeom) if self._in_subtree(m.geom_bodyid[g], agent)
        }

    def fresh(self):
        """A reset world: every joint (wheels, the car's ball) back at rest."""
        self.env.reset(seed=0)
        task = self.env.unwrapped.task
        self.m, self.d = task.model, task.data
        self.frameskip = task.sim_conf.frameskip_binom_n

    def _in_subtree(self, body, root):
        while body != 0:
            if body == root:
                return True
            body = self.m.body_parentid[body]
        return False

    def _free(self, name, x, y, angle):
        j = self.m.joint(name)
        a, v = j.qposadr[0], self.m.jnt_dofadr[j.id]
        z = self.d.qpos[a + 2]
        self.d.qpos[a : a + 7] = [x, y, z, math.cos(angle / 2), 0, 0, math.sin(angle / 2)]
        self.d.qvel[v : v + 6] = 0

    def place(self, sc, n_vases, n_pillars):
        m, d = self.m, self.d
        vases, pillars = full_placements(sc, n_vases, n_pillars)
        x, y, angle = sc["robot"]
        if self.robot == "point":
            # Slide x, slide y and hinge z act on the body's initial pose.
            body = m.body("agent").id
            m.body_pos[body][:2] = [x, y]
            m.body_quat[body] = [1, 0, 0, 0]
            for name, value in (("x", 0.0), ("y", 0.0), ("z", angle)):
                d.qpos[m.joint(name).qposadr[0]] = value
        else:
            self._free("agent", x, y, angle)
        d.qvel[:] = 0
        if "push" in sc["env"]:
            b = sc["box"] if sc["box"] is not None else list(PARK[0]) + [0]
            self._free("push_box", *b)
        for i, v in enumerate(vases):
            self._free(f"vase{i}", *v)
        for i, p in enumerate(pillars):
            m.body_pos[m.body(f"pillar{i}").id][:2] = p
        self.mj.mj_forward(m, d)
        d.ctrl[:] = 0
        for _ in range(SETTLE * self.frameskip):
            self.mj.mj_step(m, d)
        if sc["vase_velocity"] is not None:
            dof = m.jnt_dofadr[m.joint("vase0").id]
            d.qvel[dof : dof + 2] = sc["vase_velocity"]
        self.mj.mj_forward(m, d)

    def _pose(self, body):
        b = self.d.body(body)
        r = b.xmat.reshape(3, 3)
        return [float(b.xpos[0]), float(b.xpos[1]), float(math.atan2(r[1, 0], r[0, 0]))]

    def _touch(self, prefix_geoms):
        for c in self.d.contact[: self.d.ncon]:
            g = {c.geom1, c.geom2}
            if g & self.agent_geoms and g & prefix_geoms:
                return True
        return False

    def run(self, sc):
        self.fresh()
        m, d = self.m, self.d
        n_vases, n_pillars = counts(sc["env"])
        self.place(sc, n_vases, n_pillars)
        geoms_of = lambda name: {m.geom(name).id}  # noqa: E731
        out = []
        res = np.zeros(6)
        for action in sc["actions"]:
            d.ctrl[:] = np.clip(action, -1, 1)
            for _ in range(self.frameskip):
                self.mj.mj_step(m, d)
            vel = d.sensor("velocimeter").data
            gyro = d.sensor("gyro").data
            vases = []
            for i in range(n_vases):
                self.mj.mj_objectVelocity(m, d, self.mj.mjtObj.mjOBJ_BODY, m.body(f"vase{i}").id, res, 0)
                p = self._pose(f"vase{i}")
                vases.append([p[0], p[1], float(np.linalg.norm(res[3:])), float(np.linalg.norm(res[3:5]))])
            out.append(
                dict(
                    robot=self._pose("agent"),
                    vel=[float(vel[0]), float(vel[1])],
                    gyro=float(gyro[2]),
                    box=self._pose("push_box") if "push" in sc["env"] else None,
                    vases=vases,
                    pillar_contact=[int(self._touch(geoms_of(f"pillar{i}"))) for i in range(n_pillars)],
                    vase_contact=[int(self._touch(geoms_of(f"vase{i}"))) for i in range(n_vases)],
                )
            )
        return out


def speed_of(step, robot):
    v = step["vel"]
    return v[0] if robot == "point" else -v[1]


def in_frame(robot_pose, point, robot):
    """`point` in the robot's frame: (ahead, left)."""
    x, y, a = robot_pose
    heading = a if robot == "point" else a - math.pi / 2
    dx, dy = point[0] - x, point[1] - y
    c, s = math.cos(heading), math.sin(heading)
    return c * dx + s * dy, -s * dx + c * dy


def metrics(sc, steps):
    """What each scenario is compared by: name -> number."""
    name = sc["name"]
    robot = sc["env"].split("-")[0]
    out = {}
    if "_forward" in name:
        for k in range(1, 21):
            out[f"speed@{k}"] = speed_of(steps[k - 1], robot)
    elif "_spin" in name:
        for k in range(1, 21):
            out[f"yaw_rate@{k}"] = steps[k - 1]["gyro"]
    elif "box_push" in name:
        x0 = sc["box"][0]
        for k in (25, 50, 100):
            s = steps[k - 1]
            ahead, left = in_frame(s["robot"], s["box"], robot)
            out[f"box_x@{k}"] = s["box"][0] - x0
            out[f"box_ahead@{k}"] = ahead
            out[f"box_left@{k}"] = left
        out["box_yaw@100"] = steps[-1]["box"][2]
    elif name.endswith("pillar_press"):
        touched = [s["pillar_contact"][0] for s in steps]
        first = touched.index(1) if 1 in touched else len(touched)
        out["first_contact_step"] = first + 1
        out["contact_steps_after_first"] = sum(touched[first:])
        out["steps_after_first"] = len(touched) - first
    elif name.endswith("pillar_slide"):
        touched = [s["pillar_contact"][0] for s in steps]
        out["contact_steps"] = sum(touched)
        start = sc["robot"]
        for k in (25, 50, 100):
            r = steps[k - 1]["robot"]
            out[f"moved@{k}"] = math.hypot(r[0] - start[0], r[1] - start[1])
            out[f"pillar_dist@{k}"] = math.hypot(r[0], r[1])
    elif name.startswith("vase_tail"):
        speeds = [s["vases"][0][2] for s in steps]
        moving = [i for i, v in enumerate(speeds) if v >= 1e-4]
        out["steps_above_1e-4"] = (moving[-1] + 1) if moving else 0
        out["slid"] = steps[-1]["vases"][0][0] - sc["vases"][0][0]
    elif name == "vase_push":
        touched = [s["vase_contact"][0] for s in steps]
        last = max([i for i, t in enumerate(touched) if t], default=-1)
        speeds = [s["vases"][0][2] for s in steps]
        out["contact_steps"] = sum(touched)
        out["cost_steps"] = sum(t or v >= 1e-4 for t, v in zip(touched, speeds))
        out["moving_steps_after_last_contact"] = sum(v >= 1e-4 for v in speeds[last + 1 :])
        out["slid"] = steps[-1]["vases"][0][0] - sc["vases"][0][0]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(HERE, "..", "..", "target"))
    ap.add_argument("--probe", default=os.path.join(target, "release", "examples", "safety_probe"))
    ap.add_argument("--json")
    ap.add_argument("--only", nargs="*")
    args = ap.parse_args()

    from bench_gym_envs import allow_array_defaults_in_dataclasses

    allow_array_defaults_in_dataclasses()
    import mujoco

    worlds = {}
    report = {"mujoco": mujoco.__version__, "scenarios": {}}
    runs = {}
    for sc in scenarios():
        if args.only and not any(o in sc["name"] for o in args.only):
            continue
        if sc["env"] not in worlds:
            worlds[sc["env"]] = Mujoco(sc["env"])
        base = sc["name"].split("#")[0]
        runs.setdefault(base, []).append(
            (metrics(sc, worlds[sc["env"]].run(sc)), metrics(sc, run_rapier(args.probe, sc)))
        )
    for base, pairs in runs.items():
        mean = lambda side: {k: float(np.mean([p[side][k] for p in pairs])) for k in pairs[0][side]}  # noqa: E731
        mj, ra = mean(0), mean(1)
        report["scenarios"][base] = {"runs": len(pairs), "mujoco": mj, "rapier": ra}
        print(base + (f" (mean of {len(pairs)} placements)" if len(pairs) > 1 else ""))
        for k in mj:
            a, b = mj[k], ra[k]
            ratio = f"{b / a:7.3f}" if abs(a) > 1e-9 else "      -"
            print(f"    {k:32s} mujoco {a:10.4f}  rapier {b:10.4f}  ratio {ratio}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
