//! `saferl launch`: the roles as separate processes on this machine.
//!
//! The roles come from the one table (`roles::ROLES`). The learner listens
//! on a loopback rendezvous endpoint; the others connect to it and find
//! each other by gossip. On two or more
//! cores the learner gets its own core and the actors and recorder share
//! the other. Ctrl-C (or SIGTERM) is passed on to every child, which then
//! finishes its checkpoint or recording before exiting.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};

use saferl_wire::keys::Role;

use crate::common::{load_config, run_dir, stop_flag, write_json};
use crate::roles::ROLES;
use crate::run::recording_path;
use crate::ExperimentArgs;

struct Proc {
    name: String,
    child: Child,
    status: Option<std::process::ExitStatus>,
}

fn forward_args(exp: &ExperimentArgs, dir: &Path) -> Vec<String> {
    let mut a = vec![exp.config.display().to_string()];
    for s in &exp.set {
        a.push("--set".into());
        a.push(s.clone());
    }
    if let Some(s) = exp.seed {
        a.extend(["--seed".into(), s.to_string()]);
    }
    if let Some(s) = exp.steps {
        a.extend(["--steps".into(), s.to_string()]);
    }
    if exp.lockstep {
        a.push("--lockstep".into());
    }
    if exp.wait_for_learner {
        a.push("--wait-for-learner".into());
    }
    if let Some(r) = &exp.run {
        a.extend(["--run".into(), r.clone()]);
    }
    if let Some(e) = &exp.expert {
        a.extend(["--expert".into(), e.display().to_string()]);
    }
    if let Some(r) = &exp.resume {
        a.extend(["--resume".into(), r.display().to_string()]);
    }
    if let Some(i) = &exp.init {
        a.extend(["--init".into(), i.display().to_string()]);
    }
    a.extend(["--out".into(), dir.display().to_string()]);
    a
}

/// A word as a POSIX shell reads it back.
fn shell_quote(word: &str) -> String {
    let plain = |c: char| c.is_ascii_alphanumeric() || "-_./:=+,@".contains(c);
    if !word.is_empty() && word.chars().all(plain) {
        word.to_string()
    } else {
        format!("'{}'", word.replace('\'', "'\\''"))
    }
}

fn interrupt(child: &Child) {
    // SAFETY: kill(2) with a pid we spawned and still own (not yet reaped).
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
}

pub fn launch(
    exp: &ExperimentArgs,
    port: u16,
    summary: Option<&Path>,
    print_only: bool,
) -> Result<()> {
    let config = load_config(exp)?;
    let dir = run_dir(&config, exp);
    std::fs::create_dir_all(&dir).with_context(|| format!("create {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), config.to_toml())?;
    let exe = std::env::current_exe()?;
    let rendezvous = format!("tcp/127.0.0.1:{port}");
    let cores = core_affinity::get_core_ids().map_or(1, |c| c.len());
    let (hub_cpu, other_cpu) = if cores >= 2 {
        (Some(1), Some(0))
    } else {
        (None, None)
    };
    let common = forward_args(exp, &dir);
    let learner_summary = dir.join("learner-summary.json");
    let stop = stop_flag();

    // One process per instance of each role in the table; the hub (the
    // learner) first, listening where the others connect.
    let mut plan: Vec<(String, Vec<String>)> = Vec::new();
    let rows = ROLES
        .iter()
        .filter(|r| r.hub)
        .chain(ROLES.iter().filter(|r| !r.hub));
    for row in rows {
        let n = (row.instances)(&config);
        for id in 0..n {
            let mut args: Vec<String> = row.command.iter().map(|w| w.to_string()).collect();
            args.extend(common.iter().cloned());
            if row.hub {
                args.extend(["--listen".into(), rendezvous.clone()]);
                args.extend(["--summary".into(), learner_summary.display().to_string()]);
            } else {
                args.extend(["--connect".into(), rendezvous.clone()]);
                args.extend(["--listen".into(), "tcp/127.0.0.1:0".into()]);
            }
            if n > 1 || row.role == Role::Actor {
                args.extend(["--id".into(), id.to_string()]);
            }
            if let Some(c) = if row.hub { hub_cpu } else { other_cpu } {
                args.extend(["--cpu".into(), c.to_string()]);
            }
            let name = match n {
                1 => row.role.to_string(),
                _ => format!("{}-{id}", row.role),
            };
            plan.push((name, args));
        }
    }
    if print_only {
        for (_, args) in &plan {
            let quoted: Vec<String> = args.iter().map(|a| shell_quote(a)).collect();
            say!(
                "{} {}",
                shell_quote(&exe.display().to_string()),
                quoted.join(" ")
            );
        }
        return Ok(());
    }
    let mut procs = Vec::new();
    for (name, args) in plan {
        let child = Command::new(&exe)
            .args(&args)
            .spawn()
            .with_context(|| format!("start {name}"))?;
        say_err!("launch: {name} (pid {})", child.id());
        procs.push(Proc {
            name,
            child,
            status: None,
        });
    }

    let start = Instant::now();
    let mut interrupted_at: Option<Instant> = None;
    loop {
        for p in procs.iter_mut().filter(|p| p.status.is_none()) {
            if let Some(s) = p.child.try_wait()? {
                if !s.success() {
                    say_err!("launch: {} exited with {s}", p.name);
                }
                p.status = Some(s);
            }
        }
        if procs.iter().all(|p| p.status.is_some()) {
            break;
        }
        // A failed role cannot be waited for: stop the others cleanly.
        let failed = procs.iter().any(|p| p.status.is_some_and(|s| !s.success()));
        if (stop.load(Ordering::SeqCst) || failed) && interrupted_at.is_none() {
            interrupted_at = Some(Instant::now());
            for p in procs.iter().filter(|p| p.status.is_none()) {
                interrupt(&p.child);
            }
        }
        if interrupted_at.is_some_and(|t| t.elapsed() > Duration::from_secs(60)) {
            for p in procs.iter_mut().filter(|p| p.status.is_none()) {
                say_err!("launch: {} did not stop; killing it", p.name);
                let _ = p.child.kill();
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let wall_s = start.elapsed().as_secs_f64();
    let failed: Vec<String> = procs
        .iter()
        .filter(|p| !p.status.is_some_and(|s| s.success()))
        .map(|p| {
            format!(
                "{} ({})",
                p.name,
                p.status.map_or("unknown".into(), |s| s.to_string())
            )
        })
        .collect();
    let recording: Option<PathBuf> = recording_path(&config, &dir).filter(|p| p.exists());
    if let Ok(bytes) = std::fs::read(&learner_summary) {
        let mut value: serde_json::Value = serde_json::from_slice(&bytes)?;
        value["wall_s"] = serde_json::json!(wall_s);
        value["recording"] = serde_json::json!(recording);
        value["mode"] = serde_json::json!("processes");
        write_json(&dir.join("summary.json"), &value)?;
        if let Some(p) = summary {
            write_json(p, &value)?;
        }
    }
    if let Some(r) = &recording {
        say!("recording: {}", r.display());
    }
    if failed.is_empty() {
        Ok(())
    } else {
        Err(anyhow!(
            "roles that did not finish cleanly: {}",
            failed.join(", ")
        ))
    }
}
