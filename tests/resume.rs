//! Resume that really resumes: a lockstep run resumed from a checkpoint
//! taken at an episode boundary is bit-identical (episode returns, final
//! checkpoint) to the same run uninterrupted. The resumed run refills its
//! replay buffer from the run's own recording, which goes on past the
//! checkpoint (the interrupted run kept going): the new segment's
//! `resumed_from` supersedes that tail.

mod common;

use std::path::{Path, PathBuf};

use common::*;

/// Run `cfg` in lockstep with a periodic checkpoint at the first episode
/// end after `every` env steps; the run folder.
fn run_uninterrupted(dir: &Path, cfg: &Path, every: u64, extra: &[&str]) -> PathBuf {
    let out = dir.join("uninterrupted");
    let every = format!("checkpoint.every_steps={every}");
    let mut args = vec![
        "run",
        cfg.to_str().unwrap(),
        "--lockstep",
        "--quiet",
        "--set",
        &every,
        "--set",
        "checkpoint.at_episode_end=true",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_ok(saferl().args(&args));
    out
}

/// The first periodic checkpoint of a run folder.
fn periodic_checkpoint(run: &Path) -> PathBuf {
    let found: Vec<(u64, PathBuf)> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("update-")
        })
        .map(|p| {
            (
                read_json(p.join("checkpoint.json"))["env_steps"]
                    .as_u64()
                    .unwrap(),
                p,
            )
        })
        .collect();
    found.into_iter().min().expect("a periodic checkpoint").1
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// Copy the finished run `a` (its recording goes on past the checkpoint, as
/// a crashed run's does) and resume the copy from its first periodic
/// checkpoint; the copy's folder and its summary.
fn resume_a_copy(dir: &Path, cfg: &Path, a: &Path, extra: &[&str]) -> (PathBuf, serde_json::Value) {
    let ck = periodic_checkpoint(a);
    let meta = read_json(ck.join("checkpoint.json"));
    let point = &meta["resume"]["actors"]["0"];
    assert_eq!(point["open"], false, "taken at an episode end: {point}");
    let b = dir.join("resumed");
    copy_dir(a, &b);
    let ck_b = b.join("checkpoints").join(ck.file_name().unwrap());
    let summary = dir.join("resumed.json");
    run_ok(
        saferl()
            .args(["run", cfg.to_str().unwrap(), "--lockstep", "--quiet"])
            .args(["--resume", ck_b.to_str().unwrap()])
            .args(["--summary", summary.to_str().unwrap()])
            .args(extra),
    );
    (b, read_json(&summary))
}

/// Resume a copy of the finished run and check it ends exactly where the
/// uninterrupted run ended.
fn resume_matches(dir: &Path, cfg: &Path, a: &Path, extra: &[&str]) -> serde_json::Value {
    let (b, s) = resume_a_copy(dir, cfg, a, extra);
    assert!(
        b.join("recording-1.mcap").exists(),
        "the resumed run writes a new segment"
    );
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let (ra, rb) = (episode_returns(a), episode_returns(&b));
    assert!(ra.len() >= 3, "{} episodes", ra.len());
    assert_eq!(
        bits(&ra),
        bits(&rb),
        "episode returns differ after the resume"
    );
    let model = |d: &Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert!(
        model(a) == model(&b),
        "the final checkpoints (networks, optimisers, streams) differ"
    );
    let ua = read_json(a.join("summary.json"));
    assert_eq!(
        s["env_steps"], ua["env_steps"],
        "counters go on from the checkpoint"
    );
    assert_eq!(s["updates"], ua["updates"]);
    assert_eq!(s["eval_returns"], ua["eval_returns"]);
    assert!(
        s["weights_version"].as_u64() >= ua["weights_version"].as_u64(),
        "weights versions only grow across the resume"
    );
    s
}

#[test]
fn sac_resumed_at_a_checkpoint_is_bit_identical_to_the_uninterrupted_run() {
    let dir = scratch("resume-sac");
    let cfg = small_config(&dir, "resume-sac", "sac", 2000);
    let a = run_uninterrupted(&dir, &cfg, 1000, &[]);
    resume_matches(&dir, &cfg, &a, &[]);
}

#[test]
fn loop_td3_resumed_at_a_checkpoint_is_bit_identical_to_the_uninterrupted_run() {
    let dir = scratch("resume-loop");
    let text = format!(
        r#"
[run]
name = "resume-loop"
seed = 5
env_steps = 700
[env]
name = "inverted-pendulum"
[agent]
algo = "td3"
hidden = [32, 32]
batch_size = 32
warmup_steps = 200
[actor]
batch_steps = 1
wait_timeout_s = 30
[loop]
model_train_every = 150
plan_timeout_ms = 2000
augment = false
{TINY_PLANNER}{TINY_MODEL}"#
    );
    let cfg = dir.join("resume-loop.toml");
    std::fs::write(&cfg, text).unwrap();
    // The checkpoint after the second model fit: the resumed learner and
    // planner go on with a fitted model, its optimiser and the critics.
    let a = run_uninterrupted(&dir, &cfg, 400, &[]);
    let s = resume_matches(&dir, &cfg, &a, &[]);
    assert!(
        s["planned_steps"].as_u64().unwrap() > 0,
        "the resumed actor planned"
    );
}

/// A run that does not record keeps its data in its checkpoints
/// (`checkpoint.store_buffer`): the resume needs no recording and is
/// bit-identical all the same.
#[test]
fn a_run_without_a_recording_resumes_from_the_data_in_its_checkpoint() {
    let dir = scratch("resume-stored");
    let cfg = small_config(&dir, "resume-stored", "sac", 1600);
    let stored = [
        "--set",
        "record.enabled=false",
        "--set",
        "checkpoint.store_buffer=true",
    ];
    let a = run_uninterrupted(&dir, &cfg, 800, &stored);
    assert!(periodic_checkpoint(&a).join("data.bin").exists());
    assert!(!a.join("recording.mcap").exists());
    let (b, sb) = resume_a_copy(&dir, &cfg, &a, &stored);
    let model = |d: &Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert!(model(&a) == model(&b), "the final checkpoints differ");
    let sa = read_json(a.join("summary.json"));
    assert_eq!(sa["eval_returns"], sb["eval_returns"]);
    assert_eq!(sa["updates"], sb["updates"]);

    // A config that changes what the run is refuses to resume, naming the key.
    let out = saferl()
        .args(["run", cfg.to_str().unwrap(), "--lockstep", "--quiet"])
        .args(["--resume", b.to_str().unwrap(), "--set", "agent.gamma=0.9"])
        .args(stored)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("agent.gamma"), "{err}");
}

/// Learning from a recording is learning from the stream it recorded: an
/// offline learner (`saferl learner --from`, no actors) with the run's own
/// seed ends with the run's learner's exact networks, optimisers and
/// streams; another seed learns other weights from the same data.
#[test]
fn an_offline_learner_on_a_recording_with_its_seed_is_the_recorded_learner() {
    let dir = scratch("offline-from");
    let cfg = small_config(&dir, "offline-from", "sac", 1200);
    let online = dir.join("online");
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--lockstep",
        "--quiet",
        "--out",
        online.to_str().unwrap(),
    ]));
    let offline = |tag: &str, seed: &str| {
        let out = dir.join(tag);
        let summary = dir.join(format!("{tag}.json"));
        run_ok(saferl().args([
            "learner",
            cfg.to_str().unwrap(),
            "--from",
            online.to_str().unwrap(),
            "--seed",
            seed,
            "--run",
            tag,
            "--out",
            out.to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ]));
        (out, read_json(&summary))
    };
    let model = |d: &Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    let (same, s) = offline("same-seed", "3");
    assert_eq!(s["env_steps"], 1200);
    assert_eq!(
        s["updates"],
        read_json(online.join("summary.json"))["updates"]
    );
    assert!(
        model(&same) == model(&online),
        "the offline learner differs from the recorded one"
    );
    let (other, _) = offline("other-seed", "4");
    assert!(model(&other) != model(&online));
    // A recording with nothing to learn from is refused by name.
    let out = saferl()
        .args([
            "learner",
            cfg.to_str().unwrap(),
            "--from",
            "/nonexistent.mcap",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nonexistent"));
}

/// A reward learner of its own (`run.reward_learner = "separate"`) resumes
/// with the learner: the learner forwards what it refills, the reward
/// learner restores its state from the same checkpoint, and the resumed
/// split run ends bit for bit where the uninterrupted one-process run
/// ends (f-IRL on the reacher's expert density: a reward update every 300
/// steps, 6 of them before the checkpoint at 1,200).
#[test]
fn a_reward_learner_of_its_own_resumes_with_the_learner() {
    let dir = scratch("resume-reward-learner");
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/firl-reacher-trace.toml");
    let steps = ["--steps", "2400"];
    let a = run_uninterrupted(&dir, &cfg, 1200, &steps);
    let separate = [&steps[..], &["--set", "run.reward_learner=\"separate\""]].concat();
    let (b, sb) = resume_a_copy(&dir, &cfg, &a, &separate);
    let model = |d: &Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert!(model(&a) == model(&b), "the final checkpoints differ");
    let sa = read_json(a.join("summary.json"));
    assert_eq!(sa["model_version"], 8, "{sa}");
    assert_eq!(sa["model_version"], sb["model_version"]);
    assert_eq!(sa["eval_returns"], sb["eval_returns"]);
}
