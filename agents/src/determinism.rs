//! Seeded libtorch computations in a multi-threaded process.
//!
//! libtorch's default generator is process-global: two threads that each seed it and then draw
//! (parameter initialisation, `randn`) interleave their draws, and neither run is reproducible
//! (the first CI run of the self-check caught exactly this between two parallel tests). Every
//! code path that draws from it, seeded or not, must therefore run under this one process-wide
//! lock; a single draw outside it (a VarStore initialised elsewhere) breaks every seeded run
//! that overlaps it.

use std::sync::Mutex;

static TORCH_RNG: Mutex<()> = Mutex::new(());

/// Seeds libtorch's generator and runs `f` while no other seeded section can draw from it.
pub fn with_torch_seed<T>(seed: i64, f: impl FnOnce() -> T) -> T {
    // A panic in another seeded section leaves the generator in some state, which the seeding
    // below replaces: the poison carries no information worth failing for.
    let _guard = TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    tch::manual_seed(seed);
    f()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    #[test]
    fn parallel_seeded_sections_do_not_interleave() {
        let draw = || {
            with_torch_seed(5, || {
                (0..50)
                    .map(|_| Tensor::randn([64], (Kind::Float, tch::Device::Cpu)).sum(Kind::Float).double_value(&[]))
                    .collect::<Vec<f64>>()
            })
        };
        let reference = draw();
        let handles: Vec<_> = (0..4).map(|_| std::thread::spawn(draw)).collect();
        for h in handles {
            assert_eq!(h.join().expect("thread"), reference);
        }
    }
}
