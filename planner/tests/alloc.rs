//! Planning allocates nothing once its buffers have grown: a counting global
//! allocator watches whole `plan` calls (on every thread of the planner).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use saferl_core::nn::packed::Kernel;
use saferl_planner::bench::{thesis_config, thesis_nets};
use saferl_planner::{Known, Plan, Planner, PlannerConfig, Query};

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A SIMD kernel of `num/src/nn/packed.rs` (AVX-512 or AVX2) is
/// in use: the portable one goes through matrixmultiply, which allocates.
fn packed_kernel() -> bool {
    Kernel::detected() != Kernel::Portable
}

#[test]
fn planning_allocates_nothing_after_warm_up() {
    let (od, ad) = (17, 6);
    let nets = thesis_nets(od, ad, 2);
    for threads in [1, 2] {
        // Smaller than the benchmark so that the test stays fast.
        let cfg = PlannerConfig {
            population: 40,
            iterations: 2,
            max_batch: 4,
            ..thesis_config(threads)
        };
        let mut planner = Planner::new(cfg, od, ad, &Known::default).unwrap();
        let obs: Vec<Vec<f32>> = (0..3).map(|i| vec![0.1 * i as f32; od]).collect();
        let mut plans = vec![Plan::default(); 3];
        let mut step = 0;
        let run = |planner: &mut Planner, plans: &mut Vec<Plan>, step: u64| {
            let qs: [Query; 3] = std::array::from_fn(|i| Query {
                actor: i as u32,
                env_index: 0,
                episode: 0,
                step,
                obs: &obs[i],
                explore: true,
            });
            planner.plan(&nets, &qs, plans);
        };
        // Warm-up: buffers grow, warm-start entries appear.
        for _ in 0..4 {
            run(&mut planner, &mut plans, step);
            step += 1;
        }
        assert!(ALLOCS.load(Ordering::Relaxed) > 0, "the counter counts");
        let per_plan: Vec<u64> = (0..3)
            .map(|_| {
                let before = ALLOCS.load(Ordering::Relaxed);
                run(&mut planner, &mut plans, step);
                step += 1;
                ALLOCS.load(Ordering::Relaxed) - before
            })
            .collect();
        if packed_kernel() {
            assert_eq!(
                per_plan,
                [0, 0, 0],
                "{threads} thread(s): allocations in 3 plans"
            );
        } else {
            // The portable kernel (no AVX2, or SAFERL_KERNEL=portable) goes
            // through matrixmultiply's sgemm, which allocates its packing
            // buffer on every call (about 700 per plan here): the count must
            // stay level from plan to plan.
            let (lo, hi) = (
                per_plan.iter().min().unwrap(),
                per_plan.iter().max().unwrap(),
            );
            assert!(
                hi - lo <= 16,
                "{threads} thread(s): allocations per plan grow: {per_plan:?}"
            );
        }
    }
}
