//! The planner service over a real (in-process) zenoh session: no model, no
//! reply; with weights, valid replies; concurrent queries batched; bad
//! requests counted and dropped.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Barrier};
use std::time::{Duration, Instant};

use saferl_bus::{declare_alive, NetOptions, Outbox};
use saferl_core::nn::ensemble::{Ensemble, EnsembleConfig};
use saferl_core::nn::{Activation, Mlp, MlpSpec};
use saferl_core::rng::Rng;
use saferl_planner::{run_planner, PlannerConfig, PlannerOptions};
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{self as wire, ModelWeights, PlanReply, PlanRequest, PolicyHead, Weights};
use zenoh::{Session, Wait};

fn request(actor: u32, obs: Vec<f32>) -> PlanRequest {
    PlanRequest {
        actor,
        env_index: 0,
        episode: 0,
        step: 0,
        obs,
        explore: true,
    }
}

/// Every reply to one query within `timeout`.
fn ask(session: &Session, keys: &Keys, req: &PlanRequest, timeout: Duration) -> Vec<PlanReply> {
    let replies = session
        .get(keys.plan())
        .payload(wire::encode(req))
        .timeout(timeout)
        .wait()
        .unwrap();
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            out.push(
                wire::decode::<PlanReply>(&sample.payload().to_bytes()).expect("a valid reply"),
            );
        }
    }
    out
}

fn mlp_weights(net: &str, sizes: Vec<usize>, head: Option<PolicyHead>, rng: &mut Rng) -> Weights {
    let spec = MlpSpec::new(sizes, Activation::Relu, Activation::Identity);
    let mlp: Mlp = Mlp::new(spec.clone(), rng);
    Weights {
        net: net.into(),
        version: 4,
        learner: 7,
        spec,
        params: mlp.params().to_vec(),
        head,
        trained_steps: 0,
        updates: 0,
    }
}

#[test]
fn the_service_answers_and_batches_concurrent_queries() {
    let session = NetOptions::embedded().open().unwrap();
    let keys = Keys::new("planner-service-test").unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let cfg = PlannerConfig {
        population: 30,
        actor_trajectories: 2,
        elites: 5,
        iterations: 2,
        horizon: 3,
        max_batch: 16,
        ..Default::default()
    };
    let opts = PlannerOptions {
        planner: cfg,
        env: "pendulum".into(),
        keys: keys.clone(),
        id: 0,
        stop: stop.clone(),
        linger: Duration::from_millis(400),
        ready: Some(ready_tx),
        learner_gone: Duration::from_secs(10),
    };
    let s = session.clone();
    let planner = std::thread::spawn(move || run_planner(&s, opts));
    ready_rx
        .recv_timeout(Duration::from_secs(20))
        .expect("the planner starts");

    // No model yet: the query is finalised with no reply, at once.
    let t = Instant::now();
    assert!(ask(
        &session,
        &keys,
        &request(9, vec![1.0, 0.0, 0.0]),
        Duration::from_secs(5)
    )
    .is_empty());
    assert!(
        t.elapsed() < Duration::from_secs(3),
        "no-model queries must not hang"
    );

    // Weights: a small ensemble, a SAC actor and Q1 for pendulum (3 obs, 1 action).
    let mut rng = Rng::new(1);
    let ens_cfg = EnsembleConfig {
        members: 3,
        elites: 2,
        hidden: vec![16, 16],
        weight_decay: vec![0.0; 3],
        ..Default::default()
    };
    let model = ModelWeights {
        learner: 7,
        ..Ensemble::new(3, 1, false, ens_cfg, &mut rng).to_weights(1, 0)
    };
    let head = PolicyHead::SquashedGaussian {
        log_std_min: -20.0,
        log_std_max: 2.0,
    };
    let actor = mlp_weights("actor", vec![3, 16, 16, 2], Some(head), &mut rng);
    let q1 = mlp_weights("q1", vec![4, 16, 16, 1], None, &mut rng);
    // Their learner, 7, is one of the run's: its liveliness token is there.
    let _learner = declare_alive(&session, keys.alive(Role::Learner, 7)).unwrap();
    let model_out = Outbox::<ModelWeights>::new(&session, keys.weights("dynamics")).unwrap();
    let actor_out = Outbox::<Weights>::new(&session, keys.weights("actor")).unwrap();
    let q1_out = Outbox::<Weights>::new(&session, keys.weights("q1")).unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        // Again each time: weights that overtake their learner's token are a stranger's.
        model_out.send(&model).unwrap();
        actor_out.send(&actor).unwrap();
        q1_out.send(&q1).unwrap();
        let r = ask(
            &session,
            &keys,
            &request(9, vec![1.0, 0.0, 0.0]),
            Duration::from_secs(5),
        );
        if r.first()
            .is_some_and(|r| r.model_version == 1 && r.policy_version == 4 && r.value_version == 4)
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "weights never reached the planner: {r:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }

    // A policy of a higher version from a learner that never joined is
    // rejected, not installed.
    let stranger = Weights {
        learner: 8,
        version: 100,
        ..actor.clone()
    };
    actor_out.send(&stranger).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let r = ask(
        &session,
        &keys,
        &request(9, vec![1.0, 0.0, 0.0]),
        Duration::from_secs(5),
    );
    assert_eq!(r[0].policy_version, 4, "a stranger's policy was installed");

    // Eight actors ask at once: all answered, in fewer batches than queries.
    let n = 8;
    let barrier = Arc::new(Barrier::new(n));
    let askers: Vec<_> = (0..n as u32)
        .map(|a| {
            let (s, k, b) = (session.clone(), keys.clone(), barrier.clone());
            std::thread::spawn(move || {
                b.wait();
                let obs = vec![
                    (a as f32 * 0.7).cos(),
                    (a as f32 * 0.7).sin(),
                    0.1 * a as f32,
                ];
                ask(&s, &k, &request(a, obs), Duration::from_secs(20))
            })
        })
        .collect();
    for h in askers {
        let replies = h.join().unwrap();
        assert_eq!(replies.len(), 1, "one reply per query");
        let r = &replies[0];
        assert_eq!(r.action.len(), 1);
        assert!(r.action[0].abs() <= 1.0 && r.action[0].is_finite());
        assert!((0.0..=1.0).contains(&r.actor_elite_fraction));
        assert_eq!(r.model_version, 1);
    }

    // A request of the wrong width is rejected, not answered.
    assert!(ask(
        &session,
        &keys,
        &request(1, vec![0.0; 5]),
        Duration::from_secs(3)
    )
    .is_empty());

    stop.store(true, Ordering::Relaxed);
    let report = planner.join().unwrap().unwrap();
    assert!(
        report.largest_batch >= 2,
        "concurrent queries were not batched: {report:?}"
    );
    assert!(report.batches < report.queries, "{report:?}");
    assert!(report.no_model >= 1 && report.rejected >= 1, "{report:?}");
    assert!(report.replies > n as u64, "{report:?}");
}
