use saferl_num::nn::{gemm, Strided};
fn main() {
    let (m, k, n) = (256usize, 256usize, 256usize);
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0.0f32; m * n];
    for (name, sa, sb, sc) in [
        (
            "rm rm rm",
            Strided::row_major(m, k),
            Strided::row_major(k, n),
            Strided::row_major(m, n),
        ),
        (
            "fwd: W rm, X cm, Y cm",
            Strided::row_major(m, k),
            Strided::col_major(k, n),
            Strided::col_major(m, n),
        ),
        (
            "dW: dZ cm, X^T, dW rm",
            Strided::col_major(m, k),
            Strided::col_major(n, k).t(),
            Strided::row_major(m, n),
        ),
        (
            "dX: W^T, dZ cm, dX cm",
            Strided::row_major(k, m).t(),
            Strided::col_major(k, n),
            Strided::col_major(m, n),
        ),
        (
            "cm cm cm",
            Strided::col_major(m, k),
            Strided::col_major(k, n),
            Strided::col_major(m, n),
        ),
    ] {
        let reps = 400;
        for _ in 0..20 {
            gemm(1.0, &a, sa, &b, sb, 0.0, &mut c, sc);
        }
        let t = std::time::Instant::now();
        for _ in 0..reps {
            gemm(1.0, &a, sa, &b, sb, 0.0, &mut c, sc);
        }
        let s = t.elapsed().as_secs_f64();
        println!(
            "{name}: {:.1} GFLOP/s",
            2.0 * (m * k * n * reps) as f64 / s / 1e9
        );
    }
}
