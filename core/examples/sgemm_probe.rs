use saferl_core::nn::{gemm, Strided};
fn main() {
    for &(m, k, n) in &[(256usize, 256usize, 256usize), (256, 4, 256), (1, 256, 256), (512,512,512), (200,200,400)] {
        let a = vec![0.5f32; m * k];
        let b = vec![0.25f32; k * n];
        let mut c = vec![0.0f32; m * n];
        let reps = (2e9 / (2.0 * (m * k * n) as f64)).max(10.0) as usize;
        let t = std::time::Instant::now();
        for _ in 0..reps {
            gemm(1.0, &a, Strided::row_major(m, k), &b, Strided::row_major(k, n), 0.0, &mut c, Strided::row_major(m, n));
        }
        let s = t.elapsed().as_secs_f64();
        println!("{m}x{k}x{n}: {:.1} GFLOP/s", 2.0 * (m * k * n * reps) as f64 / s / 1e9);
    }
}
