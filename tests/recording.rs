//! Recordings survive crashes, and replay republishes them.

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;
use saferl_bus::NetOptions;
use saferl_record::Recording;
use saferl_wire::{self as wire, EpisodeSummary};
use zenoh::Wait;

fn episode(i: u64) -> Vec<u8> {
    wire::encode(&EpisodeSummary {
        actor: 0,
        episode: i,
        env_index: 0,
        ret: i as f64,
        cost: 0.0,
        length: 1,
        env_steps: i,
        policy_version: 0,
        terminated: true,
    })
}

/// `saferl record` of run `run` into `path` (with `extra` arguments),
/// listening for the test's own session, which it returns once the
/// recorder is there.
fn recorder(cfg: &Path, run: &str, path: &Path, extra: &[&str]) -> (Proc, zenoh::Session) {
    let endpoint = free_endpoint();
    let rec = Proc::spawn(
        "recorder",
        saferl()
            .arg("record")
            .arg(cfg)
            .args(["--listen", &endpoint, "--path"])
            .arg(path)
            .args(extra),
    );
    let session = NetOptions {
        connect: vec![endpoint],
        ..Default::default()
    }
    .open()
    .unwrap();
    assert!(saferl_bus::wait_for_liveliness(
        &session,
        &format!("saferl/{run}/alive/recorder/*"),
        Duration::from_secs(30)
    )
    .unwrap());
    (rec, session)
}

/// A recorder killed with SIGKILL leaves a file that reads up to its last
/// complete chunk; one stopped with SIGINT leaves a complete file.
#[test]
fn a_killed_recorder_leaves_a_readable_recording() {
    let dir = scratch("recorder-crash");
    let cfg = small_config(&dir, "crash", "sac", 100);
    for sig in [libc::SIGKILL, libc::SIGINT] {
        let path = dir.join(format!("rec-{sig}.mcap"));
        let (mut rec, session) =
            recorder(&cfg, "crash", &path, &["--set", "record.flush_every_s=0.2"]);
        for i in 0..300 {
            session
                .put("saferl/crash/episode/0", episode(i))
                .wait()
                .unwrap();
        }
        // Past a flush interval: those 300 are in complete chunks.
        std::thread::sleep(Duration::from_millis(1500));
        for i in 300..310 {
            session
                .put("saferl/crash/episode/0", episode(i))
                .wait()
                .unwrap();
        }
        std::thread::sleep(Duration::from_millis(50));
        rec.signal(sig);
        let status = rec.child.take().unwrap().wait().unwrap();
        let file = Recording::read(&path).unwrap();
        let returns: Vec<f64> = episode_returns(&path);
        assert!(
            returns.len() >= 300,
            "signal {sig}: only {} episodes survived",
            returns.len()
        );
        assert_eq!(
            returns[..300],
            (0..300).map(|i| i as f64).collect::<Vec<_>>()[..]
        );
        if sig == libc::SIGINT {
            assert!(status.success(), "SIGINT is a clean stop: {status}");
            assert!(file.truncated.is_none(), "{:?}", file.truncated);
            assert_eq!(returns.len(), 310);
        }
        // inspect reads the file either way.
        run_ok(saferl().args(["inspect", path.to_str().unwrap(), "--json"]));
    }
}

#[test]
fn replay_republishes_a_recording_under_a_new_run_name() {
    let dir = scratch("replay");
    let cfg = small_config(&dir, "original", "sac", 600);
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--quiet",
        "--out",
        dir.join("orig").to_str().unwrap(),
    ]));
    let original = dir.join("orig/recording.mcap");
    let copy = dir.join("copy.mcap");
    let endpoint = &free_endpoint();
    // The recorder of the new run stops by itself on the replayed control/stop
    // (control messages are replayed with --with-control only, the replay
    // then holding the recorded learner's liveliness token under the new name).
    let mut rec = Proc::spawn(
        "recorder",
        saferl().args([
            "record",
            cfg.to_str().unwrap(),
            "--run",
            "replayed",
            "--listen",
            endpoint,
            "--path",
            copy.to_str().unwrap(),
        ]),
    );
    std::thread::sleep(Duration::from_millis(500));
    run_ok(saferl().args([
        "replay",
        original.to_str().unwrap(),
        "--fast",
        "--run",
        "replayed",
        "--with-control",
        "--connect",
        endpoint,
    ]));
    rec.wait_ok(Duration::from_secs(60));
    let a = Recording::read(&original).unwrap().channel_counts();
    let b = Recording::read(&copy).unwrap().channel_counts();
    let renamed: Vec<(String, u64)> = a
        .into_iter()
        .map(|(k, n)| (k.replace("saferl/original/", "saferl/replayed/"), n))
        .collect();
    let mut r = renamed.clone();
    let mut b2 = b.clone();
    r.sort();
    b2.sort();
    assert_eq!(r, b2, "every message arrives once under the new name");
    assert_eq!(episode_returns(&original), episode_returns(&copy));
}

/// A replay without `--with-control` sends no control message (no stop,
/// no acknowledgement, no collection request): it cannot stop or steer a
/// live run of the recorded name. With the flag it sends them all.
#[test]
fn replay_sends_no_control_messages_unless_asked() {
    use saferl_wire::{AnyMessage, Control};
    use std::sync::{Arc, Mutex};

    let dir = scratch("replay-control");
    let path = dir.join("live.mcap");
    let mut rec = saferl_record::McapRecorder::create(
        &path,
        &saferl_core::config::RecordConfig::default(),
        std::collections::BTreeMap::from([("run".to_string(), "live".to_string())]),
    )
    .unwrap();
    for i in 0..20 {
        let bytes = episode(i);
        let msg = wire::decode_any(&bytes).unwrap();
        rec.write("saferl/live/episode/0", &bytes, &msg, i).unwrap();
        let ack = Control::Ack {
            actor: 0,
            consumed_steps: i,
            weights_version: i,
            learner: 7,
        };
        rec.write(
            "saferl/live/control/ack/0",
            &wire::encode(&ack),
            &AnyMessage::Control(ack),
            i,
        )
        .unwrap();
    }
    let controls = [
        (
            "saferl/live/control/collect",
            Control::Collect {
                weights_version: 1,
                steps: 100,
            },
        ),
        (
            "saferl/live/control/stop",
            Control::Stop {
                reason: "budget".into(),
                learner: 7,
            },
        ),
    ];
    for (key, c) in controls {
        rec.write(key, &wire::encode(&c), &AnyMessage::Control(c), 30)
            .unwrap();
    }
    rec.finish().unwrap();

    // A live run of that name: a session that sees every key under it.
    let endpoint = free_endpoint();
    let session = NetOptions {
        listen: vec![endpoint.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let seen: Arc<Mutex<Vec<String>>> = Arc::default();
    let s = seen.clone();
    let _sub = session
        .declare_subscriber("saferl/live/**")
        .callback(move |sample| {
            s.lock()
                .unwrap()
                .push(sample.key_expr().as_str().to_string())
        })
        .wait()
        .unwrap();
    let wait_for = |n: usize| {
        let start = std::time::Instant::now();
        while seen.lock().unwrap().len() < n && start.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(300));
        std::mem::take(&mut *seen.lock().unwrap())
    };

    let out = run_ok(saferl().args([
        "replay",
        path.to_str().unwrap(),
        "--fast",
        "--connect",
        &endpoint,
    ]));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        said.contains("replayed 20 messages") && said.contains("22 control messages dropped"),
        "{said}"
    );
    let keys = wait_for(20);
    assert_eq!(keys.len(), 20, "{keys:?}");
    assert!(
        keys.iter().all(|k| k == "saferl/live/episode/0"),
        "{keys:?}"
    );

    let out = run_ok(saferl().args([
        "replay",
        path.to_str().unwrap(),
        "--fast",
        "--with-control",
        "--connect",
        &endpoint,
    ]));
    assert!(String::from_utf8_lossy(&out.stdout).contains("replayed 42 messages"));
    let keys = wait_for(42);
    assert_eq!(keys.len(), 42, "{keys:?}");
    assert!(keys.iter().any(|k| k == "saferl/live/control/stop"));
    assert_eq!(
        keys.iter().filter(|k| k.contains("/control/ack/")).count(),
        20
    );
}

/// A recording on a disk that fills up stops; the run does not: it
/// finishes its budget, says so (stderr and `recording_error` in the
/// summary), and the file reads up to its last complete chunk. The small
/// disk is a 256 KiB tmpfs in a mount namespace of the test's own (CI runs
/// as root); the file is copied out before the namespace ends.
#[test]
fn a_full_disk_stops_the_recording_not_the_run() {
    let dir = scratch("recorder-disk-full");
    let cfg = small_config(&dir, "disk-full", "sac", 20_000);
    let (disk, summary, copy) = (
        dir.join("disk"),
        dir.join("summary.json"),
        dir.join("copy.mcap"),
    );
    let rec = disk.join("recording.mcap");
    let script = format!(
        "'{bin}' run '{cfg}' --lockstep --quiet --out '{out}' --summary '{summary}' \
           --set 'record.path=\"{rec}\"' --set record.flush_every_s=0.05 --set record.chunk_kib=16
         rc=$?; cp '{rec}' '{copy}'; exit $rc",
        bin = env!("CARGO_BIN_EXE_saferl"),
        cfg = cfg.display(),
        out = dir.join("run").display(),
        summary = summary.display(),
        rec = rec.display(),
        copy = copy.display(),
    );
    let out = with_small_disk(&disk, 256, &script);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the run failed: {stderr}");
    let s: serde_json::Value = read_json(&summary);
    assert_eq!(s["env_steps"], 20_000, "the run finished its budget: {s}");
    let error = s["recording_error"].as_str().unwrap_or_default();
    assert!(error.contains("No space left"), "{s}");
    assert!(stderr.contains("the run goes on unrecorded"), "{stderr}");
    let size = std::fs::metadata(&copy).unwrap().len();
    assert!(size <= 256 << 10, "{size} bytes on a 256 KiB disk");
    let file = Recording::read(&copy).unwrap();
    let batches = file
        .messages
        .iter()
        .filter(|m| m.topic == "saferl/disk-full/exp/0")
        .count();
    assert!(
        (1..400).contains(&batches),
        "{batches} of the run's 400 batches read back"
    );
    run_ok(saferl().args(["inspect", copy.to_str().unwrap(), "--json"]));
}

/// Valid messages on more keys than a recording may hold channels for
/// (each key a binary and a JSON channel; MCAP numbers channels with 16
/// bits, and 65,536 topics once killed the recorder before it finished its
/// file): those beyond the bound are dropped and counted, and the recorder
/// still finishes a whole file on SIGINT.
#[test]
fn a_recording_holds_a_bounded_number_of_channels() {
    let dir = scratch("recorder-channels");
    let cfg = small_config(&dir, "channels", "sac", 100);
    let path = dir.join("rec.mcap");
    let (mut rec, session) = recorder(&cfg, "channels", &path, &[]);
    let keys = saferl_record::MAX_CHANNELS / 2 + 1000;
    for i in 0..keys {
        let m = wire::Metrics {
            role: "actor".into(),
            id: i as u32,
            env_steps: 1,
            updates: 0,
            wall_s: 0.0,
            values: vec![("x".into(), 1.0)],
        };
        session
            .put(
                format!("saferl/channels/metrics/actor/{i}"),
                wire::encode(&m),
            )
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    std::thread::sleep(Duration::from_secs(2));
    rec.signal(libc::SIGINT);
    let out = rec.wait_ok(Duration::from_secs(60));
    let line = String::from_utf8_lossy(&out.stdout);
    let file = Recording::read(&path).unwrap();
    assert!(file.truncated.is_none(), "{:?}", file.truncated);
    let channels = file.channel_counts().len();
    assert!(
        (saferl_record::MAX_CHANNELS - 16..=saferl_record::MAX_CHANNELS).contains(&channels),
        "{channels} channels"
    );
    // At least the thousand keys past the bound, rejected: "(N messages, M rejected)".
    let rejected: u64 = line
        .rsplit(", ")
        .next()
        .and_then(|t| t.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no rejection count in {line:?}"));
    assert!(rejected >= 1000, "{line}");
}

/// `inspect` streams a recording: a 270 MB file (75 policies of a million
/// scarcely compressible parameters) is read with a peak memory far below its
/// size (loading it whole took twice its size: its bytes, then its messages).
#[test]
fn inspect_streams_a_large_recording() {
    let dir = scratch("recording-large");
    let path = dir.join("large.mcap");
    let cfg = saferl_core::config::RecordConfig::default();
    let mut rec = saferl_record::McapRecorder::create(&path, &cfg, Default::default()).unwrap();
    let spec = saferl_core::nn::MlpSpec::new(
        vec![999, 1000],
        saferl_core::nn::Activation::Relu,
        saferl_core::nn::Activation::Identity,
    );
    let mut rng = saferl_core::rng::Rng::new(5);
    let params: Vec<f32> = (0..spec.num_params())
        .map(|_| rng.next_u64() as u32 as f32)
        .collect();
    for version in 1..=75 {
        let w = wire::Weights {
            net: "actor".into(),
            version,
            learner: 1,
            spec: spec.clone(),
            params: params.iter().map(|p| p + version as f32).collect(),
            head: None,
            trained_steps: 0,
            updates: 0,
        };
        let bytes = wire::encode(&w);
        rec.write(
            "saferl/large/weights/actor",
            &bytes,
            &wire::AnyMessage::Weights(w),
            version,
        )
        .unwrap();
    }
    rec.finish().unwrap();
    let size = std::fs::metadata(&path).unwrap().len();
    assert!(size > 250 << 20, "{size} bytes");
    // Reaped by wait4 below, which also gives its peak memory.
    #[allow(clippy::zombie_processes)]
    let child = saferl()
        .args(["inspect", path.to_str().unwrap(), "--json"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let out = {
        let mut stdout = String::new();
        std::io::Read::read_to_string(&mut child.stdout.unwrap(), &mut stdout).unwrap();
        stdout
    };
    let (mut status, mut usage) = (0, unsafe { std::mem::zeroed::<libc::rusage>() });
    // SAFETY: wait4(2) on our own child, into locals.
    assert_eq!(unsafe { libc::wait4(pid, &mut status, 0, &mut usage) }, pid);
    assert!(
        libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
        "{out}"
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["channels"][0]["messages"], 75, "{v}");
    let peak = usage.ru_maxrss as u64 * 1024;
    eprintln!(
        "inspect: peak {} MB on a {} MB file",
        peak >> 20,
        size >> 20
    );
    assert!(
        peak < size / 3,
        "inspect peaked at {} MB on a {} MB file",
        peak >> 20,
        size >> 20
    );
}
