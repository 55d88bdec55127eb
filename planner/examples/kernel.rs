//! Packed-kernel GEMM rates at the planner's shapes (development aid).
use saferl_core::nn::packed::{padded_ld, PackedMlp, PackedScratch};
use saferl_core::nn::{gemm, Activation, Mlp, MlpSpec, Strided};
use saferl_core::rng::Rng;
use std::time::Instant;

fn cpu() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

/// Best per-call thread CPU time over chunks.
fn best<F: FnMut()>(mut f: F, reps: usize) -> f64 {
    f();
    let mut b = f64::INFINITY;
    for _ in 0..20 {
        let t = cpu();
        for _ in 0..reps {
            f();
        }
        b = b.min((cpu() - t) / reps as f64);
    }
    let _ = Instant::now();
    b
}

fn main() {
    let mut rng = Rng::new(1);
    for (sizes, act, n) in [
        (vec![200, 200], Activation::Identity, 432usize),
        (vec![200, 200], Activation::Silu, 432),
        (vec![23, 200], Activation::Silu, 432),
        (vec![200, 36], Activation::Identity, 432),
        (vec![256, 256], Activation::Relu, 432),
        (vec![256, 256], Activation::Identity, 2112),
        (vec![23, 200, 200, 200, 200, 36], Activation::Silu, 432),
        (vec![17, 256, 256, 6], Activation::Relu, 2160),
        (vec![23, 256, 256, 1], Activation::Relu, 2160),
    ] {
        let spec = MlpSpec::new(sizes.clone(), act, Activation::Identity);
        let mlp: Mlp = Mlp::new(spec.clone(), &mut rng);
        let p = PackedMlp::new(&mlp, None, None);
        let ld = padded_ld(n);
        let x = vec![0.1f32; sizes[0] * ld];
        let mut s = PackedScratch::new();
        let t = best(
            || {
                std::hint::black_box(p.forward(&x, ld, n, &mut s));
            },
            20,
        );
        let fl = p.flops_per_sample() as f64 * n as f64;
        // matrixmultiply on the same product (first layer only)
        let (k, m) = (sizes[0], sizes[1]);
        let w = vec![0.01f32; m * k];
        let mut y = vec![0.0f32; m * ld];
        let t2 = best(
            || {
                gemm(
                    1.0,
                    &w,
                    Strided::row_major(m, k),
                    &x,
                    Strided {
                        rows: k,
                        cols: n,
                        rs: ld,
                        cs: 1,
                    },
                    0.0,
                    &mut y,
                    Strided {
                        rows: m,
                        cols: n,
                        rs: ld,
                        cs: 1,
                    },
                )
            },
            20,
        );
        println!("{sizes:?} {act:?} n={n}: packed {:.1} GFLOP/s ({:.1} us); sgemm first layer {:.1} GFLOP/s", fl / t / 1e9, t * 1e6, 2.0 * (m * k * n) as f64 / t2 / 1e9);
    }
}
