//! Helpers for the end-to-end tests: the `saferl` binary, scratch folders,
//! small fast configs and processes that are always cleaned up.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A loopback TCP port the OS reports free, so that tests (and two test runs
/// on one host) do not collide on fixed ports. The listener is dropped
/// before the caller's process binds the port, so another program could
/// take it in between; the OS hands out ephemeral ports in rotation, which
/// makes that unlikely, and within one test binary no port is given twice.
pub fn free_port() -> u16 {
    static GIVEN: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap();
    loop {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free loopback port")
            .port();
        if !given.contains(&port) {
            given.push(port);
            return port;
        }
    }
}

/// `tcp/127.0.0.1:<a free port>`: an endpoint for a process to listen on
/// and others to connect to.
pub fn free_endpoint() -> String {
    format!("tcp/127.0.0.1:{}", free_port())
}

pub fn saferl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_saferl"))
}

/// A fresh folder under the target directory, removed first if it exists.
pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A small, fast SAC/TD3 pendulum config (tiny networks: these tests check plumbing).
pub fn small_config(dir: &Path, name: &str, algo: &str, steps: u64) -> PathBuf {
    let text = format!(
        r#"
[run]
name = "{name}"
seed = 3
env_steps = {steps}
[env]
name = "pendulum"
[agent]
algo = "{algo}"
hidden = [32, 32]
batch_size = 32
warmup_steps = 200
publish_every = 20
[actor]
batch_steps = 50
wait_timeout_s = 30
[eval]
episodes = 2
"#
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// Run to completion; panic with its output if it fails.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("start saferl");
    if !out.status.success() {
        panic!(
            "{:?} failed ({}):\nstdout:\n{}\nstderr:\n{}",
            cmd,
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    out
}

/// A child process killed on drop, so a failing test leaves nothing running.
pub struct Proc {
    pub name: String,
    pub child: Option<Child>,
}

impl Proc {
    pub fn spawn(name: &str, cmd: &mut Command) -> Proc {
        let child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("start {name}: {e}"));
        Proc {
            name: name.into(),
            child: Some(child),
        }
    }

    /// Wait up to `timeout` for a clean exit; panic with the output otherwise.
    pub fn wait_ok(&mut self, timeout: Duration) -> Output {
        let start = Instant::now();
        loop {
            let child = self.child.as_mut().unwrap();
            if child.try_wait().unwrap().is_some() {
                break;
            }
            if start.elapsed() > timeout {
                let _ = child.kill();
                let out = self.child.take().unwrap().wait_with_output().unwrap();
                panic!(
                    "{} did not finish within {timeout:?}:\nstdout:\n{}\nstderr:\n{}",
                    self.name,
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let out = self.child.take().unwrap().wait_with_output().unwrap();
        if !out.status.success() {
            panic!(
                "{} failed ({}):\nstdout:\n{}\nstderr:\n{}",
                self.name,
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        out
    }

    /// Whether the process has not exited yet.
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| c.try_wait().unwrap().is_none())
    }

    pub fn signal(&self, sig: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on a child we own and have not reaped.
            unsafe {
                libc::kill(c.id() as libc::pid_t, sig);
            }
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `saferl ROLE CONFIG --out DIR` joining a run over loopback: the learner
/// listens at `rendezvous`, every other role connects to it; `extra` args follow.
pub fn role(role: &str, cfg: &Path, out: &Path, rendezvous: &str, extra: &[&str]) -> Proc {
    let mut cmd = saferl();
    cmd.args([role, cfg.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    if role == "learner" {
        cmd.args(["--listen", rendezvous]);
    } else {
        cmd.args(["--connect", rendezvous, "--listen", "tcp/127.0.0.1:0"]);
    }
    Proc::spawn(role, cmd.args(extra))
}

/// The learner `role` of `cfg` (the rendezvous), writing its summary to
/// `<out>/learner.json`, whose path comes back with it.
pub fn learner_with_summary(cfg: &Path, out: &Path, rendezvous: &str) -> (Proc, PathBuf) {
    let summary = out.join("learner.json");
    let args = ["--summary", summary.to_str().unwrap()];
    (role("learner", cfg, out, rendezvous, &args), summary)
}

/// Episode returns in recorded order, from a recording.
/// Every episode's return in a run's recording (all its segments).
pub fn episode_returns(path: &Path) -> Vec<f64> {
    let rec = saferl_record::Recording::read_run(path).unwrap();
    rec.decoded()
        .filter_map(|(_, m)| match m {
            Ok(saferl_wire::AnyMessage::Episode(e)) => Some(e.ret),
            _ => None,
        })
        .collect()
}

/// A JSON file (a run's summary), parsed.
pub fn read_json(path: impl AsRef<Path>) -> serde_json::Value {
    let path = path.as_ref();
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{} is not JSON: {e}", path.display()))
}

/// A small CEM-AG planner table for LOOP test configs.
pub const TINY_PLANNER: &str = r#"[planner]
horizon = 3
population = 16
actor_trajectories = 2
elites = 4
iterations = 2
particles = 2
propagation = "ts_inf"
"#;

/// A small ensemble fitted briefly, and one evaluation episode: the end of
/// every LOOP test config.
pub const TINY_MODEL: &str = r#"[dynamics]
members = 3
elites = 2
hidden = [32, 32]
weight_decay = [2.5e-5, 5e-5, 1e-4]
max_epochs = 2
[eval]
episodes = 1
"#;

/// Run `script` (sh) with a `kib`-KiB tmpfs mounted at `disk`, in a mount
/// namespace of its own (root needed, as CI runs): a small disk to fill.
/// The tmpfs ends with the script: copy out what is to be read after.
pub fn with_small_disk(disk: &Path, kib: u64, script: &str) -> Output {
    std::fs::create_dir_all(disk).unwrap();
    let script = format!(
        "mount -t tmpfs -o size={kib}k saferl-test '{}' || exit 90\n{script}",
        disk.display()
    );
    let out = Command::new("unshare")
        .args(["--mount", "--propagation", "private", "sh", "-c", &script])
        .output()
        .expect("unshare (util-linux)");
    assert_ne!(
        out.status.code(),
        Some(90),
        "no tmpfs could be mounted (root needed): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}
