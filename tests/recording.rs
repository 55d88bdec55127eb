//! Recordings survive crashes, and replay republishes them.

mod common;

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

/// A recorder killed with SIGKILL leaves a file that reads up to its last
/// complete chunk; one stopped with SIGINT leaves a complete file.
#[test]
fn a_killed_recorder_leaves_a_readable_recording() {
    let dir = scratch("recorder-crash");
    let cfg = small_config(&dir, "crash", "sac", 100);
    for sig in [libc::SIGKILL, libc::SIGINT] {
        let path = dir.join(format!("rec-{sig}.mcap"));
        let endpoint = free_endpoint();
        let mut rec = Proc::spawn(
            "recorder",
            saferl().args([
                "record",
                cfg.to_str().unwrap(),
                "--listen",
                &endpoint,
                "--path",
                path.to_str().unwrap(),
                "--set",
                "record.flush_every_s=0.2",
            ]),
        );
        let session = NetOptions {
            connect: vec![endpoint.clone()],
            listen: vec!["tcp/127.0.0.1:0".into()],
            ..Default::default()
        }
        .open()
        .unwrap();
        assert!(saferl_bus::wait_for_liveliness(
            &session,
            "saferl/crash/alive/recorder/*",
            Duration::from_secs(30)
        )
        .unwrap());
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
    // The recorder of the new run stops by itself on the replayed control/stop.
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
