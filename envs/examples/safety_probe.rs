//! The rapier side of `envs/tools/calibrate_safety_robots.py scenarios`:
//! runs a Safety Gym task from placements and actions read on stdin and
//! prints what Safety Gym's MuJoCo world would be read for, so the tool can
//! hold the two side by side (pushing the box, sliding along a pillar, a
//! vase's velocity tail, the robots' step responses).
//!
//! Usage: `safety_probe < commands`. One command per line, numbers separated
//! by spaces, world coordinates (angles in radians):
//! - `E NAME SEED`: make and reset a task (`point-push1`, `car-goal2`, ...);
//! - `R x y angle`: place the robot at rest;
//! - `B x y angle`: place the push box at rest;
//! - `V i x y angle`: place vase `i` at rest; `W i vx vy`: set its velocity;
//! - `P i x y`: place pillar `i`;
//! - `A u0 u1`: one environment step with this action; prints one JSON
//!   object: the robot's pose, its body-frame velocity (velocimeter) and yaw
//!   rate (gyro), the box's pose, each vase's `[x, y, speed]`, whether the
//!   robot touched each pillar and each vase, and the step's cost.
//!
//! Lines starting with `#` and empty lines are ignored.

use std::io::{BufRead, BufWriter, Write};

use saferl_envs::safety::{Config, Robot, Safety, Task};
use saferl_envs::Env;

fn task(name: &str) -> Option<Config> {
    let (robot, rest) = name.split_once('-')?;
    let robot = match robot {
        "point" => Robot::Point,
        "car" => Robot::Car,
        _ => return None,
    };
    let (task, level) = if let Some(l) = rest.strip_prefix("goal") {
        (Task::Goal, l)
    } else {
        (Task::Push, rest.strip_prefix("push")?)
    };
    let level = level.parse().ok().filter(|l| *l == 1 || *l == 2)?;
    Some(Config::new(robot, task, level))
}

fn list(xs: impl Iterator<Item = String>) -> String {
    format!("[{}]", xs.collect::<Vec<_>>().join(","))
}

fn main() {
    let mut env: Option<(Safety, Vec<f32>)> = None;
    let stdin = std::io::stdin();
    let mut out = BufWriter::new(std::io::stdout().lock());
    for (lineno, line) in stdin.lock().lines().enumerate() {
        let line = line.expect("stdin");
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fail = |what: &str| -> ! {
            eprintln!("line {}: {what}: {line:?}", lineno + 1);
            std::process::exit(2);
        };
        let mut words = line.split_whitespace();
        let cmd = words.next().expect("a command");
        if cmd == "E" {
            let name = words.next().unwrap_or_else(|| fail("E NAME SEED"));
            let cfg = task(name).unwrap_or_else(|| fail("unknown task"));
            let seed = words
                .next()
                .and_then(|s| s.parse().ok())
                .unwrap_or_else(|| fail("E NAME SEED"));
            let mut safety = Safety::new(cfg);
            let mut obs = vec![0.0; safety.spec().obs_dim];
            safety.reset(Some(seed), &mut obs);
            env = Some((safety, obs));
            continue;
        }
        let nums: Vec<f32> = words
            .map(|w| w.parse().unwrap_or_else(|_| fail("bad number")))
            .collect();
        let (safety, obs) = env.as_mut().unwrap_or_else(|| fail("E must come first"));
        let index = |k: f32| k as usize;
        match (cmd, nums.as_slice()) {
            ("R", &[x, y, a]) => safety.place_robot([x, y, a]),
            ("B", &[x, y, a]) => safety.place_box([x, y, a]),
            ("V", &[i, x, y, a]) => safety.place_vase(index(i), [x, y, a]),
            ("W", &[i, vx, vy]) => safety.set_vase_velocity(index(i), [vx, vy]),
            ("P", &[i, x, y]) => safety.place_pillar(index(i), [x, y]),
            ("A", &[u0, u1]) => {
                let step = safety.step(&[u0, u1], obs);
                let part = |name: &str| &obs[Safety::part_of(safety.config(), name).expect(name)];
                let (vel, gyro) = (part("velocimeter"), part("gyro"));
                let f = |x: f32| format!("{x:e}");
                let flag = |b: bool| if b { "1" } else { "0" }.to_string();
                let speeds = safety.vase_speeds();
                let vases = list(
                    safety
                        .vase_poses()
                        .iter()
                        .zip(&speeds)
                        .map(|(p, s)| list([p[0], p[1], *s].into_iter().map(f))),
                );
                let boxed = safety
                    .box_pose()
                    .map(|b| list(b.into_iter().map(f)))
                    .unwrap_or_else(|| "null".into());
                writeln!(
                    out,
                    "{{\"robot\":{},\"vel\":{},\"gyro\":{},\"box\":{boxed},\"vases\":{vases},\
                     \"pillar_contact\":{},\"vase_contact\":{},\"cost\":{}}}",
                    list(safety.robot_pose().into_iter().map(f)),
                    list(vel[..2].iter().copied().map(f)),
                    f(gyro[2]),
                    list((0..safety.pillars().len()).map(|i| flag(safety.touches_pillar(i)))),
                    list((0..speeds.len()).map(|i| flag(safety.touches_vase(i)))),
                    f(step.cost),
                )
                .expect("stdout");
            }
            _ => fail("unknown command or wrong count"),
        }
    }
}
