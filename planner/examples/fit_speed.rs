//! How long one ensemble fit takes at HalfCheetah's sizes (development aid):
//! `cargo run --release -p saferl-planner --example fit_speed [transitions] [threads]`.
use saferl_core::nn::ensemble::{Ensemble, EnsembleConfig, ModelData};
use saferl_core::rng::Rng;
use std::time::Instant;

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000);
    let threads: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let (od, ad) = (17, 6);
    let mut rng = Rng::new(0);
    let mut v = |k: usize| (0..k).map(|_| rng.normal_f32()).collect::<Vec<f32>>();
    let (obs, act, next, rew) = (v(n * od), v(n * ad), v(n * od), v(n));
    let cfg = EnsembleConfig {
        max_epochs: 1,
        fit_threads: threads,
        ..Default::default()
    };
    let mut rng = Rng::new(1);
    let mut ens = Ensemble::new(od, ad, false, cfg, &mut rng);
    let data = ModelData {
        obs: &obs,
        action: &act,
        next_obs: &next,
        reward: &rew,
        cost: &[],
    };
    let t = Instant::now();
    let r = ens.fit(&data, &mut rng);
    let s = t.elapsed().as_secs_f64();
    // forward + backward (input gradient skipped on layer 0) ~ 3 x forward.
    let flop = 3.0
        * 7.0
        * (r.train_samples as f64)
        * ens.members()[0].spec().forward_flops_per_sample() as f64;
    println!(
        "{n} transitions, 1 epoch, {threads} thread(s): {s:.2} s, {:.1} GFLOP/s of training GEMMs",
        flop / s / 1e9
    );
}
