//! Run one algorithm's update in a loop, for profilers: `profile_update sac|td3 [iters]`.
use saferl_core::config::{Config, Registered};
use saferl_core::rng::Rng;
use saferl_learner::{make_agent, Batch, Learning, ReplayBuffer};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let algo = args.get(1).map(String::as_str).unwrap_or("sac");
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(500);
    let text = format!("[run]\nname = \"p\"\nenv_steps = 1\n[env]\nname = \"pendulum\"\n[agent]\nalgo = \"{algo}\"\n");
    let cfg = Config::from_toml(&text, &[], Registered::default()).unwrap();
    let mut rng = Rng::new(0);
    let (od, ad) = (3, 1);
    let Learning::OffPolicy(mut agent) = make_agent(&cfg, od, ad, &mut rng).unwrap() else {
        panic!("{algo} is not off-policy");
    };
    let mut buf = ReplayBuffer::new(od, ad, 10_000);
    for _ in 0..10_000 {
        let o: Vec<f32> = (0..od).map(|_| rng.normal_f32()).collect();
        buf.push(&o, &[rng.uniform_f32(-1.0, 1.0)], 1.0, 0.0, &o, false);
    }
    let mut batch = Batch::new();
    buf.sample(256, &mut rng, &mut batch);
    // Best of chunks: robust to other work on the machine.
    let chunk = 20;
    let mut best = f64::INFINITY;
    for _ in 0..iters / chunk {
        let t = std::time::Instant::now();
        for _ in 0..chunk {
            agent.update(&batch, &mut rng);
        }
        best = best.min(t.elapsed().as_secs_f64() / chunk as f64);
    }
    println!(
        "{algo}: best {:.2} ms/update, {:.1} GFLOP/s",
        1e3 * best,
        agent.flops_per_update(256) / best / 1e9
    );
}
