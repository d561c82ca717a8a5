//! Stepping many independent simulations across a few scoped threads. Each item is stepped by
//! exactly one thread and results come back in item order, so the outcome does not depend on
//! the number of threads.

/// Applies `f` to every item (with its index) on up to `threads` scoped threads; results are in
/// item order. A panic in `f` is re-raised on the caller's thread.
pub fn map_mut<T, R, F>(items: &mut [T], threads: usize, f: F) -> Vec<R>
where
    T: Send,
    R: Send,
    F: Fn(usize, &mut T) -> R + Sync,
{
    let threads = threads.max(1);
    if threads == 1 || items.len() < 2 {
        return items.iter_mut().enumerate().map(|(i, item)| f(i, item)).collect();
    }
    let chunk = items.len().div_ceil(threads);
    let f = &f;
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks_mut(chunk)
            .enumerate()
            .map(|(c, part)| {
                scope.spawn(move || {
                    part.iter_mut().enumerate().map(|(i, item)| f(c * chunk + i, item)).collect::<Vec<R>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))).collect()
    })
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
}
