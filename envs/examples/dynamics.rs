//! The rapier side of `scripts/compare_mujoco_dynamics.py`: steps a planar
//! MuJoCo body (`hopper`, `walker2d`, `half-cheetah`) from states and
//! controls read on stdin and prints the states it reaches, so the script can
//! compare them with MuJoCo's.
//!
//! Usage: `dynamics NAME < commands`. One command per line, numbers separated
//! by spaces:
//! - `S qpos... qvel...`: restore the freshly built world and set MuJoCo's
//!   `qpos`/`qvel` (nq values each; nothing is printed);
//! - `A ctrl...`: one environment step with these motor controls; prints
//!   `qpos... qvel...` of the state reached, one line, full f32 precision.
//!
//! Lines starting with `#` and empty lines are ignored. Environment
//! overrides for tuning against MuJoCo: `SAFERL_CONTACT_SOFTNESS`,
//! `SAFERL_LIMIT_SOFTNESS` ("hz,zeta" or "none"), `SAFERL_STEPS`
//! ("reps,substeps"), `SAFERL_NO_STIFFNESS=1` (no joint springs),
//! `SAFERL_MUJOCO_LIMITS=1` or `0` (MuJoCo's soft limits as joint motors, or
//! rapier's), `SAFERL_MUJOCO_CONTACTS=1`, `0` or `dmin,dmax,width,margin`
//! (MuJoCo's soft floor contacts, or rapier's rigid ones).

use std::io::{BufRead, BufWriter, Write};

use saferl_envs::planar::{PlanarBody, Softness};

fn main() {
    let name = std::env::args().nth(1).unwrap_or_else(|| {
        eprintln!("usage: dynamics hopper|walker2d|half-cheetah < commands");
        std::process::exit(2);
    });
    let model = match name.as_str() {
        "hopper" => saferl_envs::hopper::model(),
        "walker2d" => saferl_envs::walker2d::model(),
        "half-cheetah" => saferl_envs::half_cheetah::model(),
        other => {
            eprintln!("unknown planar body {other:?}");
            std::process::exit(2);
        }
    };
    let mut model = model;
    // Overrides for tuning the compliance against MuJoCo: "hz,zeta", or
    // "none" for rapier's defaults (e.g. the hopper's rigid limits).
    for (var, slot) in [
        ("SAFERL_CONTACT_SOFTNESS", &mut model.softness.contact),
        ("SAFERL_LIMIT_SOFTNESS", &mut model.softness.limit),
    ] {
        if let Ok(text) = std::env::var(var) {
            *slot = match text.trim() {
                "none" => None,
                pair => Some(Softness::parse_pair(pair).unwrap_or_else(|e| {
                    eprintln!("{var}: {e} (or \"none\")");
                    std::process::exit(2);
                })),
            };
        }
    }
    // MuJoCo's own soft limits (`MujocoSoft`, its default solref/solimp).
    // ("0": rapier's own, the `SAFERL_LIMIT_SOFTNESS` ones.)
    match std::env::var("SAFERL_MUJOCO_LIMITS").as_deref() {
        Ok("1") => model.softness.mujoco_limit = Some(Default::default()),
        Ok("0") => model.softness.mujoco_limit = None,
        _ => {}
    }
    // MuJoCo's soft floor contacts (`MujocoSoft::contact_dist`): "1" for
    // MuJoCo's defaults, "dmin,dmax,width,margin" (solref 0.02 1), or "0"
    // for rapier's rigid ones.
    if let Ok(text) = std::env::var("SAFERL_MUJOCO_CONTACTS") {
        model.softness.mujoco_contact = match text.trim() {
            "0" => None,
            "1" => Some(Default::default()),
            list => {
                let v: Vec<f32> = list
                    .split(',')
                    .filter_map(|x| x.trim().parse().ok())
                    .collect();
                let [dmin, dmax, width, margin] = v[..] else {
                    eprintln!("SAFERL_MUJOCO_CONTACTS: want 0, 1 or dmin,dmax,width,margin");
                    std::process::exit(2);
                };
                Some(saferl_envs::planar::MujocoContact::new(
                    [dmin, dmax, width],
                    margin,
                ))
            }
        };
    }
    // Without joint springs (`--no-stiffness` of the comparison script).
    if std::env::var("SAFERL_NO_STIFFNESS").is_ok_and(|v| v == "1") {
        for link in &mut model.links {
            link.hinge.stiffness = 0.0;
        }
    }
    // "reps,substeps": pipeline steps per env step and solver substeps per
    // pipeline step (the half-cheetah's 5,1 against 1,5, say).
    if let Some(text) = std::env::var("SAFERL_STEPS").ok().filter(|t| !t.is_empty()) {
        let parsed = text
            .split_once(',')
            .and_then(|(r, s)| Some((r.trim().parse().ok()?, s.trim().parse().ok()?)));
        let Some((reps, substeps)) = parsed else {
            eprintln!("SAFERL_STEPS: want \"reps,substeps\", got {text:?}");
            std::process::exit(2);
        };
        model.reps = reps;
        model.substeps = substeps;
    }
    let mut body = PlanarBody::new(&model);
    let n = body.nq();
    let (mut qpos, mut qvel) = (vec![0.0f32; n], vec![0.0f32; n]);
    let stdin = std::io::stdin();
    let mut out = BufWriter::new(std::io::stdout().lock());
    for (lineno, line) in stdin.lock().lines().enumerate() {
        let line = line.expect("stdin");
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut words = line.split_whitespace();
        let cmd = words.next().expect("command");
        let nums: Vec<f32> = words
            .map(|w| {
                w.parse()
                    .unwrap_or_else(|_| panic!("line {}: bad number {w:?}", lineno + 1))
            })
            .collect();
        match cmd {
            "S" => {
                assert_eq!(nums.len(), 2 * n, "line {}: S takes 2 nq", lineno + 1);
                body.set_state(&nums[..n], &nums[n..]);
            }
            "A" => {
                assert_eq!(nums.len(), n - 3, "line {}: A takes nu", lineno + 1);
                body.step(&nums);
                body.qpos(&mut qpos);
                body.qvel(&mut qvel);
                let text: Vec<String> = qpos.iter().chain(&qvel).map(|x| x.to_string()).collect();
                writeln!(out, "{}", text.join(" ")).expect("stdout");
            }
            other => panic!("line {}: unknown command {other:?}", lineno + 1),
        }
    }
}
