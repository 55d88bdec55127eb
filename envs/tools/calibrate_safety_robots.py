#!/usr/bin/env python3
"""Measure Safety Gym's point and car robots in MuJoCo, on flat ground, for
the planar robot models in envs/src/safety.rs.

For each control the robot is driven from rest for 80 environment steps
(frame skip 10, Safety Gym's default) and its steady body-frame velocity
(finite differences, averaged over steps 30..80) and yaw rate are printed:
the car's 7x7 table over (left, right) wheel controls in units of the
actuators' force range, and the point's yaw rate against its turn control.

Usage: calibrate_safety_robots.py DIR   (DIR holds point.xml and car.xml from
openai/safety-gym's safety_gym/xmls; needs `pip install mujoco`).
"""
import sys

import mujoco
import numpy as np


def yaw(R):
    return np.arctan2(R[1, 0], R[0, 0])


def steady(path, ctrl, steps=80, settle=30):
    m = mujoco.MjModel.from_xml_path(path)
    body = m.body("robot").id
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    prev = (d.xpos[body][:2].copy(), yaw(d.xmat[body].reshape(3, 3)))
    dt = 10 * m.opt.timestep
    vs, ws = [], []
    for step in range(steps):
        d.ctrl[:] = ctrl
        for _ in range(10):
            mujoco.mj_step(m, d)
        p, y = d.xpos[body][:2].copy(), yaw(d.xmat[body].reshape(3, 3))
        v = (p - prev[0]) / dt
        w = ((y - prev[1] + np.pi) % (2 * np.pi) - np.pi) / dt
        local = d.xmat[body].reshape(3, 3)[:2, :2].T @ v
        prev = (p, y)
        if step >= settle:
            vs.append(local)
            ws.append(w)
    return np.mean(vs, 0), float(np.mean(ws))


def main():
    xmls = sys.argv[1]
    grid = [-1, -0.5, -0.25, 0, 0.25, 0.5, 1]
    print("car: rows left control, columns right control; entries [vx, vy, yaw rate]")
    for ul in grid:
        row = []
        for ur in grid:
            # The wheel motors saturate at forcerange 0.02: scale into it.
            v, w = steady(f"{xmls}/car.xml", [ul * 0.02, ur * 0.02])
            row.append(f"[{v[0]:.3f}, {v[1]:.3f}, {w:.3f}]")
        print("    [" + ", ".join(row) + "],")
    print("point: turn control -> yaw rate")
    for c in [0, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.0]:
        _, w = steady(f"{xmls}/point.xml", [0, c])
        print(f"    [{c}, {w:.3f}],")


if __name__ == "__main__":
    main()
