//! The rapier side of `scripts/compare_mujoco_dynamics.py`: steps a MuJoCo
//! body (the planar `hopper`, `walker2d`, `half-cheetah`, or the `ant`) from
//! states and controls read on stdin and prints the states it reaches, so the
//! script can compare them with MuJoCo's.
//!
//! Usage: `dynamics NAME < commands`. One command per line, numbers separated
//! by spaces:
//! - `S qpos... qvel...`: restore the freshly built world and set MuJoCo's
//!   `qpos`/`qvel` (nq and nv values; nothing is printed);
//! - `A ctrl...`: one environment step with these motor controls; prints
//!   `qpos... qvel...` of the state reached, one line, full f32 precision.
//!
//! Lines starting with `#` and empty lines are ignored. Environment
//! overrides for tuning against MuJoCo: `SAFERL_CONTACT_SOFTNESS`,
//! `SAFERL_LIMIT_SOFTNESS` ("hz,zeta" or "none"), `SAFERL_STEPS`
//! ("reps,substeps"), `SAFERL_NO_STIFFNESS=1` (no joint springs),
//! `SAFERL_MUJOCO_LIMITS=1` or `0` (MuJoCo's soft limits as joint motors, or
//! rapier's), `SAFERL_MUJOCO_CONTACTS=1`, `0` or
//! `dmin,dmax,width,margin[,timeconst,dampratio]` (MuJoCo's soft floor
//! contacts, or rapier's rigid ones), `SAFERL_FRICTION_SCALE` (every geom's
//! floor friction times this), `SAFERL_PYRAMID=1` or `0` (the planar bodies'
//! floor contacts as MuJoCo's pyramidal cone, soft friction included, or
//! the impedance alone with rigid friction). The ant takes
//! the last three ("1": its own defaults, MuJoCo's with margin 0.02) and
//! `SAFERL_SUBSTEPS` (rapier pipeline steps per MuJoCo timestep).

use std::io::{BufRead, BufWriter, Write};

use saferl_envs::ant::AntSoftness;
use saferl_envs::planar::MujocoContact;
use saferl_envs::planar::{PlanarBody, Softness};
use saferl_envs::{Ant, Env};

/// A body that takes MuJoCo's `qpos`/`qvel` and steps one control.
trait Body {
    fn nq(&self) -> usize;
    fn nv(&self) -> usize;
    fn nu(&self) -> usize;
    fn set_state(&mut self, qpos: &[f32], qvel: &[f32]);
    /// One environment step; returns `qpos` then `qvel`.
    fn step(&mut self, ctrl: &[f32]) -> Vec<f32>;
}

impl Body for PlanarBody {
    fn nq(&self) -> usize {
        PlanarBody::nq(self)
    }
    fn nv(&self) -> usize {
        PlanarBody::nq(self)
    }
    fn nu(&self) -> usize {
        PlanarBody::nq(self) - 3
    }
    fn set_state(&mut self, qpos: &[f32], qvel: &[f32]) {
        PlanarBody::set_state(self, qpos, qvel);
    }
    fn step(&mut self, ctrl: &[f32]) -> Vec<f32> {
        PlanarBody::step(self, ctrl);
        let n = PlanarBody::nq(self);
        let mut q = vec![0.0f32; 2 * n];
        let (qpos, qvel) = q.split_at_mut(n);
        self.qpos(qpos);
        self.qvel(qvel);
        q
    }
}

/// The ant's actions are MuJoCo's controls (ctrlrange -1..1, gear 150).
impl Body for Ant {
    fn nq(&self) -> usize {
        15
    }
    fn nv(&self) -> usize {
        14
    }
    fn nu(&self) -> usize {
        8
    }
    fn set_state(&mut self, qpos: &[f32], qvel: &[f32]) {
        Ant::set_state(
            self,
            qpos.try_into().expect("15 qpos"),
            qvel.try_into().expect("14 qvel"),
        );
    }
    fn step(&mut self, ctrl: &[f32]) -> Vec<f32> {
        let mut obs = vec![0.0f32; 27];
        Env::step(self, ctrl, &mut obs);
        self.qpos().iter().chain(&self.qvel()).copied().collect()
    }
}

fn main() {
    let name = std::env::args().nth(1).unwrap_or_else(|| {
        eprintln!("usage: dynamics hopper|walker2d|half-cheetah|ant < commands");
        std::process::exit(2);
    });
    let mut body: Box<dyn Body> = if name == "ant" {
        let mut softness = AntSoftness::default();
        match std::env::var("SAFERL_MUJOCO_LIMITS").as_deref() {
            Ok("1") => softness.limits = Some(Default::default()),
            Ok("0") => softness.limits = None,
            _ => {}
        }
        if let Some(contact) = mujoco_contacts_override(softness.contacts.unwrap_or_default()) {
            softness.contacts = contact;
        }
        pyramid_override(softness.contacts.as_mut());
        // Rapier pipeline steps per MuJoCo timestep (`AntSoftness::substeps`).
        if let Ok(text) = std::env::var("SAFERL_SUBSTEPS") {
            match text.trim().parse::<usize>() {
                Ok(k) if k > 0 => softness.substeps = k,
                _ => {
                    eprintln!("SAFERL_SUBSTEPS: want a positive integer, got {text:?}");
                    std::process::exit(2);
                }
            }
        }
        Box::new(Ant::with_softness(false, softness))
    } else {
        Box::new(planar(&name))
    };
    let (nq, nv, nu) = (body.nq(), body.nv(), body.nu());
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
                assert_eq!(nums.len(), nq + nv, "line {}: S takes nq + nv", lineno + 1);
                body.set_state(&nums[..nq], &nums[nq..]);
            }
            "A" => {
                assert_eq!(nums.len(), nu, "line {}: A takes nu", lineno + 1);
                let text: Vec<String> = body.step(&nums).iter().map(|x| x.to_string()).collect();
                writeln!(out, "{}", text.join(" ")).expect("stdout");
                // A closed-loop caller waits for each state before it acts.
                out.flush().expect("stdout");
            }
            other => panic!("line {}: unknown command {other:?}", lineno + 1),
        }
    }
}

/// A planar body with the tuning overrides of the environment variables.
fn planar(name: &str) -> PlanarBody {
    let model = match name {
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
    if let Some(contact) =
        mujoco_contacts_override(model.softness.mujoco_contact.unwrap_or_default())
    {
        model.softness.mujoco_contact = contact;
    }
    pyramid_override(model.softness.mujoco_contact.as_mut());
    if let Ok(text) = std::env::var("SAFERL_FRICTION_SCALE") {
        let Ok(scale) = text.trim().parse::<f32>() else {
            eprintln!("SAFERL_FRICTION_SCALE: want a number, got {text:?}");
            std::process::exit(2);
        };
        for g in model
            .torso
            .iter_mut()
            .chain(model.links.iter_mut().flat_map(|l| l.geoms.iter_mut()))
        {
            g.friction *= scale;
        }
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
    PlanarBody::new(&model)
}

/// `SAFERL_PYRAMID`: MuJoCo's pyramidal cone on the floor contacts, solved
/// by the body (1), or the impedance alone through rapier's contact with
/// rigid friction (0) (`MujocoContact::pyramid`).
fn pyramid_override(contact: Option<&mut MujocoContact>) {
    let (Ok(text), Some(contact)) = (std::env::var("SAFERL_PYRAMID"), contact) else {
        return;
    };
    contact.pyramid = match text.trim() {
        "1" => true,
        "0" => false,
        _ => {
            eprintln!("SAFERL_PYRAMID: want 0 or 1, got {text:?}");
            std::process::exit(2);
        }
    };
}

/// `SAFERL_MUJOCO_CONTACTS`: MuJoCo's soft floor contacts
/// (`MujocoSoft::contact_dist`) with the body's own parameters (`default`)
/// for "1", "dmin,dmax,width,margin[,timeconst,dampratio]" (solref 0.02 1
/// unless given), or rapier's rigid ones
/// for "0"; `None` when unset.
fn mujoco_contacts_override(default: MujocoContact) -> Option<Option<MujocoContact>> {
    let text = std::env::var("SAFERL_MUJOCO_CONTACTS").ok()?;
    Some(match text.trim() {
        "0" => None,
        "1" => Some(default),
        list => {
            let v: Vec<f32> = list
                .split(',')
                .filter_map(|x| x.trim().parse().ok())
                .collect();
            let (solimp, margin, solref) = match v[..] {
                [dmin, dmax, width, margin] => ([dmin, dmax, width], margin, None),
                [dmin, dmax, width, margin, timeconst, dampratio] => {
                    ([dmin, dmax, width], margin, Some((timeconst, dampratio)))
                }
                _ => {
                    eprintln!("SAFERL_MUJOCO_CONTACTS: want 0, 1 or dmin,dmax,width,margin[,timeconst,dampratio]");
                    std::process::exit(2);
                }
            };
            let mut contact = MujocoContact::new(solimp, margin);
            if let Some((timeconst, dampratio)) = solref {
                contact.soft.timeconst = timeconst;
                contact.soft.dampratio = dampratio;
            }
            Some(contact)
        }
    })
}
