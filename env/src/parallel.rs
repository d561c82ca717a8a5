//! Stepping many independent simulations on a persistent pool of threads (rayon's, one pool per
//! thread count asked for, started on first use and kept for the process: no thread is spawned
//! per step). Each item is stepped by exactly one thread and results come back in item order,
//! so the outcome does not depend on the number of threads.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// The pool of `threads` threads; `None` if the system refused to start one (the caller then
/// steps on its own thread).
fn pool(threads: usize) -> Option<Arc<rayon::ThreadPool>> {
    static POOLS: OnceLock<Mutex<HashMap<usize, Arc<rayon::ThreadPool>>>> = OnceLock::new();
    let mut pools = POOLS.get_or_init(Mutex::default).lock().ok()?;
    if let Some(pool) = pools.get(&threads) {
        return Some(pool.clone());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("sim-{i}-of-{threads}"))
        .build()
        .ok()
        .map(Arc::new)?;
    pools.insert(threads, pool.clone());
    Some(pool)
}

/// Applies `f` to every item (with its index) on `threads` threads, in contiguous chunks of
/// about `items / threads`: the caller's thread steps the first chunk while `threads - 1`
/// threads of a persistent pool step the others (a handover costs a wake-up, not a spawn, and
/// the caller never sleeps while there is work). Results are in item order. A panic in `f` is
/// re-raised on the caller's thread.
pub fn map_mut<T, R, F>(items: &mut [T], threads: usize, f: F) -> Vec<R>
where
    T: Send,
    R: Send,
    F: Fn(usize, &mut T) -> R + Sync,
{
    map_mut_grain(items, threads, 1, f)
}

/// A lander step's worth of work is about 5 us; handing a chunk to another core costs a wake-up
/// of an idle core (50-100 us on a virtual machine, measured with 16 landers: two threads at
/// 0.84x of one). So a thread takes at least this many landers' steps.
pub const LANDER_STEP_GRAIN: usize = 32;

/// [`map_mut`], each thread given at least `grain` items: fewer threads than asked when there is
/// too little work to pay for the handover (one thread below `2 * grain` items).
pub fn map_mut_grain<T, R, F>(items: &mut [T], threads: usize, grain: usize, f: F) -> Vec<R>
where
    T: Send,
    R: Send,
    F: Fn(usize, &mut T) -> R + Sync,
{
    let threads = threads.max(1).min((items.len() / grain.max(1)).max(1));
    let helpers = if threads == 1 { None } else { pool(threads - 1) };
    let Some(helpers) = helpers else {
        return items.iter_mut().enumerate().map(|(i, item)| f(i, item)).collect();
    };
    let chunk = items.len().div_ceil(threads);
    let mut outputs: Vec<Vec<R>> = (0..threads).map(|_| Vec::new()).collect();
    let f = &f;
    let step = move |c: usize, part: &mut [T], out: &mut Vec<R>| {
        out.extend(part.iter_mut().enumerate().map(|(i, item)| f(c * chunk + i, item)));
    };
    helpers.in_place_scope(|scope| {
        let mut parts = items.chunks_mut(chunk).zip(outputs.iter_mut()).enumerate();
        let first = parts.next();
        for (c, (part, out)) in parts {
            scope.spawn(move |_| step(c, part, out));
        }
        if let Some((c, (part, out))) = first {
            step(c, part, out);
        }
    });
    outputs.into_iter().flatten().collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn results_come_back_in_item_order_whatever_the_thread_count() {
        for threads in [1, 2, 3, 8] {
            let mut items: Vec<u64> = (0..11).collect();
            let out = super::map_mut(&mut items, threads, |i, x| {
                *x += 1;
                (i as u64) * 100 + *x
            });
            assert_eq!(out, (0..11).map(|i| i * 100 + i + 1).collect::<Vec<_>>(), "{threads} threads");
            assert_eq!(items, (1..12).collect::<Vec<_>>());
        }
    }

    #[test]
    fn the_pool_persists_between_calls() {
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..20 {
            let mut items = vec![(); 4];
            let caller = std::thread::current().id();
            let names = super::map_mut(&mut items, 2, |_, ()| {
                (std::thread::current().id() != caller).then(|| std::thread::current().name().map(str::to_string))
            });
            seen.extend(names.into_iter().flatten());
        }
        assert!(seen.iter().all(|n| n.as_deref().is_some_and(|n| n.starts_with("sim-"))), "{seen:?}");
        assert!(seen.len() <= 1, "more threads stepped than the pool has: it was not kept ({seen:?})");
    }

    #[test]
    fn too_little_work_stays_on_the_callers_thread() {
        let caller = std::thread::current().id();
        let mut items = vec![(); 10];
        let on_caller = super::map_mut_grain(&mut items, 4, 8, |_, ()| std::thread::current().id() == caller);
        assert!(on_caller.iter().all(|&c| c), "10 items at a grain of 8 are one thread's work");
        let mut items = vec![(); 40];
        let on_caller = super::map_mut_grain(&mut items, 4, 8, |_, ()| std::thread::current().id() == caller);
        assert_eq!(on_caller.iter().filter(|&&c| c).count(), 10, "four threads of 10 items, the caller's the first");
    }

    #[test]
    #[should_panic(expected = "item 3")]
    fn a_panic_in_an_item_reaches_the_caller() {
        let mut items: Vec<u32> = (0..6).collect();
        super::map_mut(&mut items, 2, |i, _| assert!(i != 3, "item {i}"));
    }
}
