//! Render one episode of an environment with a uniform-random policy:
//! `cargo run --release -p saferl-envs --example render -- NAME OUT.{gif,png} [STEPS] [SEED]`.

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: render NAME OUT.gif|OUT.png [STEPS] [SEED]");
        std::process::exit(2);
    }
    let steps = args.get(2).and_then(|s| s.parse().ok());
    let seed = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(0);
    let env = saferl_envs::make(&args[0]).unwrap_or_else(|e| panic!("{e}"));
    let mut policy = saferl_envs::render::random_policy(env.spec().act_dim, seed);
    let opts = saferl_envs::render::RenderOptions {
        seed,
        max_steps: steps,
        ..Default::default()
    };
    let report =
        saferl_envs::render::render_by_name(&args[0], &mut policy, args[1].as_ref(), &opts)
            .unwrap_or_else(|e| panic!("{e}"));
    println!("{report:?}");
}
