//! A secured cluster on loopback, through zenoh's own TLS, user/password
//! authentication and access control, with the credentials and configs
//! `saferl certs` writes: strangers cannot connect, an identity can write
//! only its own keys, and a whole run works with every role as itself.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use saferl_bus::NetOptions;
use serde_json::Value;
use zenoh::Wait as _;

/// `saferl certs` for a router on a free loopback port: (folder, router endpoint).
fn cluster(name: &str, actors: u32) -> (PathBuf, String) {
    let dir = scratch(name);
    let router = format!("tls/127.0.0.1:{}", free_port());
    run_ok(saferl().args([
        "certs",
        "--out",
        dir.join("certs").to_str().unwrap(),
        "--actors",
        &actors.to_string(),
        "--router",
        &router,
    ]));
    (dir.join("certs"), router)
}

fn open(config: &Path, listen: &[&str]) -> zenoh::Result<zenoh::Session> {
    let options = NetOptions {
        config_file: Some(config.to_path_buf()),
        listen: listen.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    };
    let config = options.zenoh_config().expect("a config saferl accepts");
    zenoh::open(config).wait()
}

/// A generated config as JSON (its first line is a comment), to derive
/// strangers' configs from.
fn json_of(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap();
    let body = text.split_once('\n').unwrap().1;
    serde_json::from_str(body).unwrap()
}

fn write_config(path: &Path, mut config: Value) -> PathBuf {
    // Try once, briefly: a refused client must fail, not wait a minute.
    config["connect"]["timeout_ms"] = Value::from(3000);
    config["connect"]["exit_on_failure"] = Value::from(true);
    std::fs::write(path, serde_json::to_string_pretty(&config).unwrap()).unwrap();
    path.to_path_buf()
}

#[test]
fn strangers_cannot_connect_and_an_actor_cannot_write_the_learners_keys() {
    let (certs, router) = cluster("secure-acl", 2);
    let port = router.rsplit(':').next().unwrap();
    let _router =
        open(&certs.join("router.json5"), &[&router]).expect("the router opens on its config");

    // Who may not connect at all.
    let actor1 = json_of(&certs.join("actor-1.json5"));
    let mut strangers: Vec<(&str, Value)> = Vec::new();
    let mut c = actor1.clone();
    c["transport"]["auth"]["usrpwd"]["password"] = Value::from("not-the-password");
    strangers.push(("a certificate with the wrong password", c));
    let mut c = actor1.clone();
    c["transport"]["auth"]["usrpwd"] = serde_json::json!({});
    strangers.push(("a certificate without a password", c));
    let mut c = actor1.clone();
    let tls = c["transport"]["link"]["tls"].as_object_mut().unwrap();
    for k in [
        "connect_certificate",
        "connect_private_key",
        "listen_certificate",
        "listen_private_key",
    ] {
        tls.remove(k);
    }
    tls.insert("enable_mtls".into(), Value::from(false));
    strangers.push(("the password without a certificate", c));
    let mut c = actor1.clone();
    c["transport"] = serde_json::json!({
        "link": { "tls": { "root_ca_certificate": certs.join("ca.pem").to_str().unwrap() } }
    });
    strangers.push(("no credentials", c));
    // A certificate (and a password the router knows, actor-1's) from another authority.
    let other = cluster("secure-acl-other-ca", 2).0;
    let mut c = actor1.clone();
    for (k, f) in [
        ("connect_certificate", "actor-1.pem"),
        ("connect_private_key", "actor-1.key"),
    ] {
        c["transport"]["link"]["tls"][k] = Value::from(other.join(f).to_str().unwrap());
    }
    strangers.push(("a certificate of another authority", c));
    let mut c = actor1.clone();
    c["connect"]["endpoints"] = serde_json::json!([format!("tcp/127.0.0.1:{port}")]);
    strangers.push(("plain TCP to the TLS port", c));
    for (i, (who, config)) in strangers.into_iter().enumerate() {
        let path = write_config(&certs.join(format!("stranger-{i}.json5")), config);
        assert!(
            open(&path, &[]).is_err(),
            "{who}: the router let a session in"
        );
    }

    // Who may: the learner and an actor, each as itself.
    let learner = open(&certs.join("learner.json5"), &[]).expect("the learner connects");
    let actor = open(&certs.join("actor-0.json5"), &[]).expect("actor 0 connects");
    let seen: Arc<Mutex<Vec<String>>> = Arc::default();
    let s = seen.clone();
    let _sub = learner
        .declare_subscriber("saferl/t/**")
        .callback(move |sample| s.lock().unwrap().push(sample.key_expr().to_string()))
        .wait()
        .unwrap();
    // Forgeries first, then what actor 0 may write; the last one tells the
    // learner that everything before it has passed the router.
    let _forged_token = actor
        .liveliness()
        .declare_token("saferl/t/alive/learner/7")
        .wait()
        .unwrap();
    let _own_token = actor
        .liveliness()
        .declare_token("saferl/t/alive/actor/0")
        .wait()
        .unwrap();
    let forged = [
        "saferl/t/weights/actor",
        "saferl/t/weights/dynamics",
        "saferl/t/control/stop",
        "saferl/t/control/ack/0",
        "saferl/t/exp/1",
        "saferl/t/spec/1",
        "saferl/t/metrics/learner/0",
        "saferl/t/plan",
        "other/t/exp/0",
    ];
    let deadline = Instant::now() + Duration::from_secs(20);
    while !seen
        .lock()
        .unwrap()
        .contains(&"saferl/t/episode/0".to_string())
    {
        // Repeated: the learner's subscription reaches the router some time after it is declared.
        for key in forged {
            actor.put(key, vec![1u8; 8]).wait().unwrap();
        }
        actor.put("saferl/t/exp/0", vec![2u8; 8]).wait().unwrap();
        actor
            .put("saferl/t/episode/0", vec![3u8; 8])
            .wait()
            .unwrap();
        assert!(
            Instant::now() < deadline,
            "actor 0's own keys never reached the learner"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(300));
    let seen = seen.lock().unwrap().clone();
    for key in forged {
        assert!(
            !seen.iter().any(|k| k == key),
            "actor 0's put on {key} reached the learner"
        );
    }
    assert!(seen.iter().any(|k| k == "saferl/t/exp/0"));

    // Liveliness: actor 0's own token is seen, its token as a learner is not.
    let tokens = |expr: &str| -> Vec<String> {
        let replies = learner
            .liveliness()
            .get(expr)
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        let mut keys = Vec::new();
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                keys.push(sample.key_expr().to_string());
            }
        }
        keys
    };
    assert_eq!(tokens("saferl/t/alive/actor/*"), ["saferl/t/alive/actor/0"]);
    assert!(tokens("saferl/t/alive/learner/*").is_empty());

    // The learner's weights reach the actor (the reverse direction is open).
    let got: Arc<Mutex<u32>> = Arc::default();
    let g = got.clone();
    let _w = actor
        .declare_subscriber("saferl/t/weights/actor")
        .callback(move |_| *g.lock().unwrap() += 1)
        .wait()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while *got.lock().unwrap() == 0 {
        learner
            .put("saferl/t/weights/actor", vec![4u8; 8])
            .wait()
            .unwrap();
        assert!(
            Instant::now() < deadline,
            "the learner's weights never reached actor 0"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Router, learner, recorder and an actor as separate processes, each with
/// its own certificate, password and the access-control list in force: the
/// run finishes and records its episodes, so the list denies nothing a run
/// needs.
#[test]
fn a_run_goes_through_a_secured_router_with_every_role_as_itself() {
    let (certs, router) = cluster("secure-run", 1);
    let dir = certs.parent().unwrap().to_path_buf();
    let cfg = small_config(&dir, "secure-run", "td3", 600);
    let out = dir.to_str().unwrap();
    let mut router_proc = Proc::spawn(
        "router",
        saferl().args([
            "router",
            "--zenoh-config",
            certs.join("router.json5").to_str().unwrap(),
            "--listen",
            &router,
        ]),
    );
    let role = |role: &str, identity: &str, extra: &[&str]| {
        let mut c = saferl();
        c.args([
            role,
            cfg.to_str().unwrap(),
            "--out",
            out,
            "--zenoh-config",
            certs.join(format!("{identity}.json5")).to_str().unwrap(),
        ]);
        c.args(extra);
        c
    };
    let summary = dir.join("learner.json");
    let mut learner = Proc::spawn(
        "learner",
        &mut role(
            "learner",
            "learner",
            &["--summary", summary.to_str().unwrap()],
        ),
    );
    let mut recorder = Proc::spawn("recorder", &mut role("record", "recorder", &[]));
    let mut actor = Proc::spawn("actor", &mut role("actor", "actor-0", &["--id", "0"]));
    actor.wait_ok(Duration::from_secs(120));
    learner.wait_ok(Duration::from_secs(120));
    recorder.wait_ok(Duration::from_secs(60));
    assert_eq!(episode_returns(&dir.join("recording.mcap")).len(), 3);
    let s: Value = read_json(&summary);
    assert_eq!(s["env_steps"], 600, "{s}");
    router_proc.signal(libc::SIGINT);
    router_proc.wait_ok(Duration::from_secs(20));
}
