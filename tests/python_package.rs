//! The Python package (`python/`): built and installed the way `pip install
//! ./python` does it, its own tests run (the Gymnasium checker on every
//! task among them), and its trajectories held to Rust's, bit for bit.
//!
//! Needs python3 with pip, maturin, gymnasium and numpy (`.ci/run` installs
//! them: `python3 -m pip install --user maturin gymnasium numpy`); the build
//! shares this workspace's target directory, so only the extension itself
//! and pyo3 are compiled anew.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use saferl_envs::{make, VecEnv};
use saferl_num::rng::Rng;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// Build and install the package once for every test here; its folder.
fn installed() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        // Beside the test binary (target/<profile>/deps/..): one install,
        // replaced by each run.
        let exe = std::env::current_exe().expect("the test binary's path");
        let dir = exe
            .parent()
            .unwrap()
            .parent()
            .unwrap()
            .join("python-package");
        std::fs::remove_dir_all(&dir).ok();
        // pip runs the build backend's `maturin` from PATH: put where `pip
        // install --user` (or a venv's pip) installs scripts there.
        let scripts = Command::new("python3")
            .args([
                "-c",
                "import os, sysconfig; print(os.pathsep.join([sysconfig.get_path('scripts'), \
                 sysconfig.get_path('scripts', os.name + '_user')]))",
            ])
            .output()
            .unwrap_or_else(|e| panic!("this test needs python3: {e}"));
        let path = format!(
            "{}:{}",
            String::from_utf8_lossy(&scripts.stdout).trim(),
            std::env::var("PATH").unwrap_or_default()
        );
        let out = Command::new("python3")
            .env("PATH", path)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--no-build-isolation",
                "--no-deps",
            ])
            .arg("--target")
            .arg(&dir)
            .arg("./python")
            .current_dir(ROOT)
            .output()
            .unwrap_or_else(|e| panic!("this test needs python3 with pip: {e}"));
        assert!(
            out.status.success(),
            "pip install ./python failed (the test needs maturin, gymnasium and numpy: \
             python3 -m pip install --user maturin gymnasium numpy):\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
}

fn python(args: &[&str]) -> std::process::Output {
    Command::new("python3")
        .args(args)
        .env("PYTHONPATH", installed())
        .current_dir(ROOT)
        .output()
        .expect("python3 runs")
}

#[test]
fn the_package_installs_and_passes_its_own_tests() {
    let out = python(&["-m", "unittest", "discover", "-s", "python/tests", "-v"]);
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "python/tests failed:\n{log}");
    // unittest prints "Ran N tests" and "OK": none may be skipped silently.
    assert!(log.contains("\nOK"), "{log}");
    assert!(!log.contains("skipped"), "{log}");
}

/// What Python does with a task: reset with `seed`, the actions in
/// `actions` (f32, one row a step), a reset without seed after each end;
/// every observation, then reward, cost, terminated, truncated of each step,
/// as raw f32.
const PY_ROLLOUT: &str = r#"
import sys
import gymnasium as gym
import numpy as np
import saferl_envs
name, seed, copies, actions, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
rows = []
if copies == 0:
    env = gym.make(saferl_envs.env_id(name))
    acts = np.fromfile(actions, dtype="<f4").reshape(-1, env.action_space.shape[0])
    obs, _ = env.reset(seed=seed)
    rows.append(obs)
    for a in acts:
        obs, r, term, trunc, info = env.step(a)
        rows += [obs, np.array([r, info["cost"], term, trunc], dtype=np.float32)]
        if term or trunc:
            obs, _ = env.reset()
            rows.append(obs)
else:
    env = gym.make_vec(saferl_envs.env_id(name), num_envs=copies)
    acts = np.fromfile(actions, dtype="<f4").reshape(-1, copies, env.single_action_space.shape[0])
    obs, _ = env.reset(seed=seed)
    rows.append(obs.ravel())
    for a in acts:
        obs, r, term, trunc, info = env.step(a)
        rows += [obs.ravel(), r, info["cost"], term.astype(np.float32), trunc.astype(np.float32)]
np.concatenate([np.asarray(x, dtype=np.float32).ravel() for x in rows]).astype("<f4").tofile(out)
"#;

/// Actions uniform in the task's bounds from a seeded generator.
fn actions(name: &str, rows: usize, seed: u64) -> Vec<f32> {
    let spec = make(name).unwrap().spec().clone();
    let mut rng = Rng::new(seed);
    (0..rows * spec.act_dim)
        .map(|k| {
            let i = k % spec.act_dim;
            rng.uniform_f32(spec.act_low[i], spec.act_high[i])
        })
        .collect()
}

/// The same rollout in Rust, as [`PY_ROLLOUT`] writes it.
fn rust_rollout(name: &str, seed: u64, copies: usize, acts: &[f32]) -> Vec<f32> {
    let mut rows = vec![];
    if copies == 0 {
        let mut env = make(name).unwrap();
        let spec = env.spec().clone();
        let mut obs = vec![0.0; spec.obs_dim];
        env.reset(Some(seed), &mut obs);
        rows.extend_from_slice(&obs);
        for a in acts.chunks(spec.act_dim) {
            let s = env.step(a, &mut obs);
            rows.extend_from_slice(&obs);
            let flags = [s.terminated as u8 as f32, s.truncated as u8 as f32];
            rows.extend_from_slice(&[s.reward, s.cost, flags[0], flags[1]]);
            if s.terminated || s.truncated {
                env.reset(None, &mut obs);
                rows.extend_from_slice(&obs);
            }
        }
    } else {
        let mut envs = VecEnv::new(name, copies, seed).unwrap();
        let ad = envs.spec().act_dim;
        rows.extend_from_slice(envs.obs());
        for a in acts.chunks(copies * ad) {
            let results = envs.step(a).to_vec();
            rows.extend_from_slice(envs.obs());
            rows.extend(results.iter().map(|r| r.step.reward));
            rows.extend(results.iter().map(|r| r.step.cost));
            rows.extend(results.iter().map(|r| r.step.terminated as u8 as f32));
            rows.extend(results.iter().map(|r| r.step.truncated as u8 as f32));
        }
    }
    rows
}

fn same_trajectory(name: &str, seed: u64, copies: usize, steps: usize) {
    let dir = installed().join("trajectories");
    std::fs::create_dir_all(&dir).unwrap();
    let tag = format!("{name}-{seed}-{copies}");
    let (act_path, out_path) = (
        dir.join(format!("{tag}.act")),
        dir.join(format!("{tag}.out")),
    );
    let acts = actions(name, steps * copies.max(1), seed + 100);
    let bytes: Vec<u8> = acts.iter().flat_map(|a| a.to_le_bytes()).collect();
    std::fs::write(&act_path, bytes).unwrap();
    let out = python(&[
        "-c",
        PY_ROLLOUT,
        name,
        &seed.to_string(),
        &copies.to_string(),
        act_path.to_str().unwrap(),
        out_path.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{tag}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let from_python: Vec<u32> = std::fs::read(&out_path)
        .unwrap()
        .chunks(4)
        .map(|b| u32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let from_rust: Vec<u32> = rust_rollout(name, seed, copies, &acts)
        .iter()
        .map(|x| x.to_bits())
        .collect();
    assert_eq!(from_python.len(), from_rust.len(), "{tag}: lengths");
    if let Some(k) = (0..from_rust.len()).find(|&k| from_python[k] != from_rust[k]) {
        panic!(
            "{tag}: value {k} differs: Python {} vs Rust {}",
            f32::from_bits(from_python[k]),
            f32::from_bits(from_rust[k])
        );
    }
}

/// A locomotion body through episode ends (the hopper falls under random
/// actions), single and vectorised.
#[test]
fn a_hopper_trajectory_is_the_same_from_python_and_rust_bit_for_bit() {
    same_trajectory("hopper", 3, 0, 600);
    same_trajectory("hopper", 4, 4, 300);
}

/// A safety task, with its costs and lidar, single and vectorised.
#[test]
fn a_point_goal_trajectory_is_the_same_from_python_and_rust_bit_for_bit() {
    same_trajectory("point-goal1", 5, 0, 1200);
    same_trajectory("point-goal1", 6, 3, 400);
}
